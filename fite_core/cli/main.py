"""Entry point of the ``fite`` command."""

from __future__ import annotations

import logging
from typing import Annotated

import typer

from fite_core.cli import (
    avatar_cmd,
    body_cmd,
    data_cmd,
    eval_cmd,
    export_cmd,
    register_cmd,
    skinning_cmd,
    synth_cmd,
    template_cmd,
)
from fite_core.cli.common import DEBUG_ENVVAR, DEBUG_HELP, FiteGroup

app = typer.Typer(
    name="fite",
    help=(
        "FITE avatars from clothed scans: body models, data, skinning, templates, avatars.\n\n"
        "Exit codes: 0 success; 1 an invalid input reported by `fite data check`; 2 a usage error, an input "
        "refused (one line: what is wrong and what is accepted) or an unexpected error (one line and a hint "
        f"to report it; the traceback only with `fite --debug ...` or {DEBUG_ENVVAR}=1)."
    ),
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    cls=FiteGroup,
)


@app.callback()
def _options(
    debug: Annotated[bool, typer.Option("--debug", envvar=DEBUG_ENVVAR, help=DEBUG_HELP)] = False,
) -> None:
    """Global options (before the command: ``fite --debug data check FILE``)."""


app.add_typer(body_cmd.app, name="body")
app.add_typer(data_cmd.app, name="data")
# Sub-commands register below, one line each.
app.command("synth")(synth_cmd.synth)
app.command("skinning")(skinning_cmd.skinning)
app.add_typer(avatar_cmd.app, name="avatar")
app.command("animate")(avatar_cmd.animate)
app.command("fit-scan")(avatar_cmd.fit_scan)
app.command("template")(template_cmd.template)
app.command("template-quality")(template_cmd.template_quality)
app.command("eval")(eval_cmd.evaluate)
app.command("plot-curves")(eval_cmd.plot_curves)
app.command("export")(export_cmd.export)
app.command("preview")(export_cmd.preview)
app.command("register")(register_cmd.register)


def main() -> None:
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    app()


if __name__ == "__main__":
    main()
