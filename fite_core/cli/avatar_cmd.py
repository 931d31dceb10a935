"""``fite avatar train``, ``fite animate`` and ``fite fit-scan``: stage two from the command line.

Every output is written atomically and only at the end, after all inputs were checked.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from fite_core.cli.common import fail, library_errors, load_motion, print_json, progress_bar

app = typer.Typer(help="Stage two: point avatars (training).", no_args_is_help=True)

METHODS = ("fite", "lbs")


def split_folders_and_templates(args: list[Path], templates: list[Path]) -> tuple[list[Path], list[Path]]:
    """Outfit folders and templates of ``fite avatar train``.

    An option takes one value, so ``--templates A.npz B.npz`` leaves ``B.npz`` among the
    positional arguments: every positional argument that is a ``.npz`` file (not a folder) is
    taken as the next template, in order.
    """
    is_template = [a.suffix == ".npz" and not a.is_dir() for a in args]
    folders = [a for a, t in zip(args, is_template, strict=True) if not t]
    extra = [a for a, t in zip(args, is_template, strict=True) if t]
    return folders, [*templates, *extra]


@app.command("train")
def train(
    outfit_dirs: Annotated[
        list[Path],
        typer.Argument(help="outfit folders from `fite synth` (OUTFIT/train/*.npz), then (optionally) the templates"),
    ],
    out: Annotated[Path, typer.Option("--out", help="avatar file to write (.pt)")],
    templates: Annotated[
        list[Path] | None,
        typer.Option(
            "--templates",
            help="one stage-one template .npz per outfit folder, in order: --templates A.npz B.npz ... "
            "(or --templates A.npz --templates B.npz)",
        ),
    ] = None,
    preset: Annotated[
        str, typer.Option("--preset", help="training preset: cpu | paper | tiny (smoke tests only; quality is poor)")
    ] = "cpu",
    steps: Annotated[int | None, typer.Option("--steps", help="optimizer steps (default: the preset's)")] = None,
    baseline: Annotated[
        str | None,
        typer.Option(
            "--baseline",
            help="'pop': the POP-like baseline on the minimal body (FITE's budget; as many points as the "
            "--templates given, else --points, else the same preset's stage-one template)",
        ),
    ] = None,
    points: Annotated[
        int | None, typer.Option("--points", help="--baseline pop without --templates: points per outfit")
    ] = None,
    body: Annotated[
        str | None, typer.Option("--body", help="body model (default: the first folder's body.npz, else built-in)")
    ] = None,
    checkpoint: Annotated[Path | None, typer.Option("--checkpoint", help="checkpoint file (default: OUT.ckpt)")] = None,
    resume: Annotated[Path | None, typer.Option("--resume", help="resume from this checkpoint")] = None,
    threads: Annotated[int | None, typer.Option("--threads", help="torch threads (default: the preset's)")] = None,
    curve: Annotated[
        Path | None,
        typer.Option(
            "--curve",
            help="write the convergence curve here (JSON): held-out Chamfer of each folder's test scans while training",
        ),
    ] = None,
    curve_every: Annotated[int, typer.Option("--curve-every", help="--curve: steps between scores")] = 100,
    curve_frames: Annotated[int, typer.Option("--curve-frames", help="--curve: test scans per outfit")] = 4,
    show_progress: Annotated[bool, typer.Option("--progress/--no-progress", help="show a progress bar")] = True,
    as_json: Annotated[bool, typer.Option("--json", help="print a JSON summary")] = False,
) -> None:
    """Train stage two on several outfits of one subject at once and write one avatar file."""
    from fite_core.body.loaders import load_body
    from fite_core.eval.baselines import TRAINED_BASELINES
    from fite_core.eval.convergence import ConvergenceMonitor
    from fite_core.eval.run import load_test_set
    from fite_core.jobs import avatar_config, avatar_job
    from fite_core.template.artefact import load_template
    from fite_core.template.inputs import STAGE_TWO_MIN_SCANS, folder_body_path, load_outfit_scans

    outfit_dirs, templates = split_folders_and_templates(outfit_dirs, templates or [])
    if baseline is not None and baseline not in TRAINED_BASELINES:
        fail(f"unknown baseline {baseline!r}; accepted: {' | '.join(TRAINED_BASELINES)}")
    if points is not None and (baseline is None or templates):
        fail("--points goes with --baseline pop without --templates; accepted: leave it out")
    if (baseline is None or templates) and len(templates) != len(outfit_dirs):
        fail(f"{len(outfit_dirs)} outfit folders but {len(templates)} templates; accepted: one --templates per folder")
    if points is not None and points < 1:
        fail(f"--points {points}; accepted: a positive number of points")
    with library_errors():
        config = avatar_config(preset, steps, threads)
        tpls = [load_template(t) for t in templates]
        folder_body = folder_body_path(outfit_dirs[0]) if outfit_dirs else None
        model = load_body(body if body is not None else folder_body if folder_body is not None else "default")
        scans = [load_outfit_scans(d, model, min_scans=STAGE_TWO_MIN_SCANS) for d in outfit_dirs]
        ckpt = checkpoint or out.with_suffix(out.suffix + ".ckpt")
        monitors = []
        if curve is not None:
            tests = [load_test_set(d) for d in outfit_dirs]
            monitors.append(ConvergenceMonitor(tests, baseline or "fite", curve_every, curve_frames))
        with progress_bar(show_progress and not as_json) as progress:
            result = avatar_job(
                scans,
                tpls,
                model,
                config,
                baseline,
                points,
                preset,
                progress=progress,
                checkpoint_path=ckpt,
                resume_from=resume,
                monitors=monitors,
            )
        result.avatar.save(out)
        if curve is not None:
            monitors[0].curve.write_json(curve)
    summary = {
        "out": str(out),
        "checkpoint": str(ckpt),
        "outfits": result.avatar.outfit_names,
        "steps": result.train.steps_done,
        "final_loss": result.train.final_loss,
        "seconds": result.train.seconds,
        "baseline": baseline,
    }
    if curve is not None:
        summary["curve"] = str(curve)
        summary["converged"] = monitors[0].curve.converged().describe()
    if as_json:
        print_json(summary)
    else:
        typer.echo(f"avatar with outfits {', '.join(summary['outfits'])} written to {out} ({summary['steps']} steps)")


def animate(
    avatar: Annotated[Path, typer.Argument(help="avatar file (.pt) from `fite avatar train`")],
    outfit: Annotated[str, typer.Option("--outfit", help="outfit name in the avatar")],
    poses: Annotated[
        Path,
        typer.Option(
            "--poses", help="pose sequence (any format of `fite data`; AMASS npz too), or 'dance' (the built-in motion)"
        ),
    ],
    out: Annotated[Path, typer.Option("--out", help="folder for frame_0000.ply ...")],
    method: Annotated[str, typer.Option("--method", help="fite (the avatar) | lbs (template by LBS only)")] = "fite",
    batch_size: Annotated[int, typer.Option("--batch-size", help="frames per forward pass")] = 8,
    show_progress: Annotated[bool, typer.Option("--progress/--no-progress", help="show a progress bar")] = True,
    as_json: Annotated[bool, typer.Option("--json", help="print a JSON summary")] = False,
) -> None:
    """Animate an outfit of an avatar with a pose sequence: one binary PLY (x y z nx ny nz) per frame."""
    from fite_core.avatar.artefact import load_avatar
    from fite_core.jobs import AnimationConfig, animation_job

    if method not in METHODS:
        fail(f"unknown method {method!r}; accepted: {' | '.join(METHODS)}")
    with library_errors():
        model = load_avatar(avatar)
        model.outfit(outfit)
        seq = load_motion(poses)
        with progress_bar(show_progress and not as_json) as progress:
            frames = animation_job(model, outfit, seq, out, AnimationConfig(method, batch_size), progress).frames
    summary = {"out": str(out), "frames": frames.num_frames, "points": int(frames.points.shape[1]), "method": method}
    if as_json:
        print_json(summary)
    else:
        typer.echo(f"{summary['frames']} frames of {summary['points']} points written to {out}")


def fit_scan(
    avatar: Annotated[Path, typer.Argument(help="avatar file (.pt)")],
    scan: Annotated[Path, typer.Argument(help="scan npz (pose, transl, scan_v, scan_f, scan_pc, scan_n)")],
    outfit: Annotated[str, typer.Option("--outfit", help="existing outfit whose template is used")],
    out: Annotated[Path, typer.Option("--out", help="avatar file to write, with the new outfit")],
    name: Annotated[
        str | None, typer.Option("--name", help="name of the new outfit (default: the scan's stem)")
    ] = None,
    steps: Annotated[int | None, typer.Option("--steps", help="optimizer steps (default 300)")] = None,
    show_progress: Annotated[bool, typer.Option("--progress/--no-progress", help="show a progress bar")] = True,
    as_json: Annotated[bool, typer.Option("--json", help="print a JSON summary")] = False,
) -> None:
    """Fit a new scan on an outfit's template, networks frozen (paper 4.4); writes a new avatar file."""
    from fite_core.avatar.artefact import load_avatar
    from fite_core.data import load_scan
    from fite_core.jobs import fit_scan_job

    with library_errors():
        model = load_avatar(avatar)
        model.outfit(outfit)
        data = load_scan(scan)
        with progress_bar(show_progress and not as_json) as progress:
            result = fit_scan_job(model, data, outfit, name or scan.stem, steps, progress)
        result.avatar.save(out)
    summary = {
        "out": str(out),
        "outfit": result.name,
        "initial_loss": result.initial_loss,
        "final_loss": result.final_loss,
        "outfits": result.avatar.outfit_names,
    }
    if as_json:
        print_json(summary)
    else:
        typer.echo(f"outfit {result.name} fitted (loss {result.initial_loss:.4g} -> {result.final_loss:.4g}), {out}")
