"""Entry point of the ``fite`` command."""

from __future__ import annotations

import logging

import typer

from fite_core.cli import avatar_cmd, body_cmd, data_cmd, eval_cmd, skinning_cmd, synth_cmd, template_cmd

app = typer.Typer(
    name="fite",
    help="FITE avatars from clothed scans: body models, data, skinning, templates, avatars.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
)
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


def main() -> None:
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    app()


if __name__ == "__main__":
    main()
