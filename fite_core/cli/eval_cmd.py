"""``fite eval``: a Table-1-style evaluation of an avatar (and its baselines) on held-out scans.

Thin wrapper around :func:`fite_core.eval.run.evaluate_avatar`. Every input is checked before
anything is animated; ``OUT_PREFIX.md`` and ``OUT_PREFIX.json`` are written atomically, at the end.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from fite_core.cli.common import err_console, fail, library_errors, print_json, progress_bar

if TYPE_CHECKING:
    from fite_core.body.model import BodyModel

METHOD_SEPARATOR = ","


def _parse_methods(text: str | None, has_pop: bool) -> list[str]:
    from fite_core.eval.run import DEFAULT_METHODS, EVAL_METHODS

    if text is None:
        return [*DEFAULT_METHODS, *(["pop", "body"] if has_pop else [])]
    methods = [m.strip() for m in text.split(METHOD_SEPARATOR) if m.strip()]
    unknown = [m for m in methods if m not in EVAL_METHODS]
    if not methods or unknown:
        fail(f"unknown methods {unknown or [text]}; accepted: a comma-separated list of {', '.join(EVAL_METHODS)}")
    if "pop" in methods and not has_pop:
        fail(
            "method 'pop' needs --pop-baseline POP_AVATAR.pt "
            "(an avatar from `fite avatar train ... --baseline pop`); accepted: give it, or leave out pop"
        )
    return methods


def _subject_body(outfit_dirs: list[Path]) -> BodyModel:
    """The body the outfit folders were made on (their ``body.npz``, as `fite avatar train` reads it)."""
    from fite_core.body.loaders import load_body
    from fite_core.template.inputs import folder_body_path

    saved = folder_body_path(outfit_dirs[0]) if outfit_dirs else None
    return load_body(saved) if saved is not None else load_body("default")


def evaluate(
    avatar: Annotated[Path, typer.Argument(help="avatar file (.pt) from `fite avatar train`")],
    outfit_dirs: Annotated[
        list[Path], typer.Argument(help="outfit folders from `fite synth` (outfit name = folder name)")
    ],
    out: Annotated[Path, typer.Option("--out", help="output prefix: writes OUT.md and OUT.json")],
    pop_baseline: Annotated[
        Path | None, typer.Option("--pop-baseline", help="pop-baseline avatar (`fite avatar train --baseline pop`)")
    ] = None,
    methods: Annotated[
        str | None,
        typer.Option(
            "--methods",
            help="comma-separated: fite,lbs,pop,body (default: fite,lbs, plus pop and body if --pop-baseline is given)",
        ),
    ] = None,
    preset: Annotated[str, typer.Option("--preset", help="evaluation preset: paper | fast | points")] = "paper",
    split: Annotated[str, typer.Option("--split", help="scan folder inside each outfit folder")] = "test",
    max_frames: Annotated[
        int | None, typer.Option("--max-frames", help="evaluate only the first N scans of each outfit")
    ] = None,
    batch_size: Annotated[int, typer.Option("--batch-size", help="frames per forward pass")] = 8,
    show_progress: Annotated[bool, typer.Option("--progress/--no-progress", help="show a progress bar")] = True,
    as_json: Annotated[bool, typer.Option("--json", help="print the results as JSON instead of the table")] = False,
) -> None:
    """Score the avatar (fite), its template by LBS only (lbs), the POP-like baseline (pop) and the minimal body
    posed by LBS (body) on held-out scans; the table states each method's training budget and flags a trained
    method worse than its floor (fite: lbs, pop: body)."""
    from fite_core.avatar.artefact import load_avatar
    from fite_core.eval.config import EvalConfig
    from fite_core.eval.run import eval_output_paths, evaluate_avatar, load_test_set

    chosen = _parse_methods(methods, pop_baseline is not None)
    md_path, json_path = eval_output_paths(out)
    with library_errors():
        config = EvalConfig.preset(preset)
        model = load_avatar(avatar)
        for d in outfit_dirs:
            model.outfit(d.name)  # unknown outfit: the error lists the avatar's outfits
        wants_pop = pop_baseline is not None and ("pop" in chosen or "body" in chosen)
        pop_model = load_avatar(pop_baseline) if wants_pop and pop_baseline is not None else None
        body = _subject_body(outfit_dirs) if "body" in chosen and pop_model is None else None
        tests = [load_test_set(d, split, max_frames) for d in outfit_dirs]
        with progress_bar(show_progress and not as_json) as progress:
            table = evaluate_avatar(model, tests, chosen, pop_model, config, batch_size, progress, body=body)
        table.write_markdown(md_path)
        table.write_json(json_path)
    if as_json:
        print_json({"markdown": str(md_path), "json": str(json_path), **table.to_dict()})
    else:
        typer.echo(table.to_markdown(), nl=False)
        err_console.print(f"written to {md_path} and {json_path}", highlight=False)


def plot_curves(
    curves: Annotated[list[Path], typer.Argument(help="curve JSON files from `fite avatar train --curve`")],
    out: Annotated[Path, typer.Option("--out", help="PNG to write")],
    title: Annotated[str, typer.Option("--title", help="the plot's title")] = "",
    as_json: Annotated[bool, typer.Option("--json", help="print the verdicts as JSON")] = False,
) -> None:
    """Plot convergence curves (held-out Chamfer while training) into one PNG and say whether each converged."""
    from fite_core.eval.convergence import load_curve
    from fite_core.eval.convergence import plot_curves as draw

    with library_errors():
        loaded = [load_curve(c) for c in curves]
        draw(loaded, out, title)
        verdicts = {c.method: c.converged() for c in loaded}
    if as_json:
        print_json({"out": str(out), "verdicts": {m: v.describe() for m, v in verdicts.items()}})
    else:
        for method, verdict in verdicts.items():
            typer.echo(f"{method}: {verdict.describe()}")
        err_console.print(f"written to {out}", highlight=False)
