"""The `mpen` command: the root group (:mod:`mpen.cli.root`), one module per command, and what the commands
share (:mod:`mpen.cli.common`). A command is a function of its module, registered here in the order that
`mpen --help` lists them."""

from mpen.cli import estimate, evaluate, fit, learn, plan, reproduce, simulate
from mpen.cli.claims import claims_app
from mpen.cli.root import app

app.command()(reproduce.reproduce)
app.command("config")(reproduce.config_keys)
app.command()(fit.fit)
app.command()(evaluate.evaluate)
app.command()(evaluate.encode)
app.command()(plan.plan)
app.command("evaluate-policy")(estimate.evaluate_policy)
app.command()(simulate.simulate)
app.command()(learn.learn)
app.add_typer(claims_app, name="claims")

__all__ = ["app"]
