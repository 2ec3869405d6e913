"""The deployable family, NumPy only: the policy a user deploys (:mod:`.policy`), model-predictive control
(:mod:`.mpc`) and the MPEN's connectors (:mod:`.connectors`) in NumPy, and the bounded, atomic file
handling (:mod:`.files`, :mod:`.limits`) that everything reading untrusted files shares. Importing it loads
neither JAX nor the rest of mpen."""
