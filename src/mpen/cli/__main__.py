"""``python -m mpen.cli``: the `mpen` command, as ``python -m mpen``."""

from mpen.cli import app

if __name__ == "__main__":  # not when a spawned worker process imports this module as __mp_main__
    app(prog_name="mpen")
