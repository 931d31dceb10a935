"""``fite synth``: build a synthetic clothed-people data set with known canonical geometry."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Annotated

import typer

from fite_core.cli.common import BETAS_HELP, library_errors, parse_betas, print_json, progress_bar


def synth(
    out: Annotated[Path, typer.Argument(help="output folder (one sub-folder per outfit)")],
    outfits: Annotated[
        str, typer.Option("--outfits", help="comma-separated outfits out of tight, skirt, dress")
    ] = "tight,skirt,dress",
    frames: Annotated[
        int, typer.Option("--frames", help="frames spread over the motion (>= 2; even: train, odd: test)")
    ] = 24,
    seed: Annotated[int, typer.Option("--seed", help="seed of the pose noise and the surface samples")] = 0,
    body: Annotated[
        str, typer.Option("--body", help="'default' (built-in body) or a .npz/.pkl body model")
    ] = "default",
    preset: Annotated[
        str, typer.Option("--preset", help="generator settings: 'default' or 'test' (small)")
    ] = "default",
    points: Annotated[int | None, typer.Option("--points", help="surface samples per scan (default: preset's)")] = None,
    resolution: Annotated[
        int | None, typer.Option("--resolution", help="marching-cubes cells along the longest side (default: preset's)")
    ] = None,
    motion: Annotated[
        Path | None, typer.Option("--motion", help="motion npz (poses T x 72, trans T x 3); default: built-in dance")
    ] = None,
    skirt_model: Annotated[
        str | None,
        typer.Option(
            "--skirt-model",
            help="how skirts and dresses move: 'diffused' (the body's diffused skinning, FITE's model; "
            "default) or 'blended' (hanging from the hips, outside FITE's model)",
        ),
    ] = None,
    rest_frame: Annotated[
        bool | None,
        typer.Option(
            "--rest-frame/--no-rest-frame",
            help="frame 0 is a calibration scan in the canonical pose (default) or a motion frame",
        ),
    ] = None,
    betas: Annotated[
        str | None,
        typer.Option(
            "--betas",
            help=f"{BETAS_HELP}; the subject is shaped by them",
        ),
    ] = None,
    shape: Annotated[
        str,
        typer.Option("--shape", help="'default' (the body's own shape, or --betas) or 'random' (seeded betas)"),
    ] = "default",
    capture_views: Annotated[
        int,
        typer.Option(
            "--capture-views",
            min=0,
            max=64,
            help="also write OUT/<outfit>-captured: the training scans as N depth cameras see them (points, "
            "holes, noise, a floor), meshed again by the scan intake (0: off)",
        ),
    ] = 0,
    capture_noise_mm: Annotated[
        float, typer.Option("--capture-noise-mm", min=0.0, max=50.0, help="depth noise of the captures (mm)")
    ] = 3.0,
    capture_floor: Annotated[
        bool, typer.Option("--capture-floor/--no-capture-floor", help="the captures include a floor plane")
    ] = True,
    show_progress: Annotated[bool, typer.Option("--progress/--no-progress", help="show a progress bar")] = True,
    as_json: Annotated[bool, typer.Option("--json", help="print a JSON summary")] = False,
) -> None:
    """Build outfits (tight, skirt, dress) on a body, pose them by a real motion and write FITE scans.

    Writes OUT/<outfit>/train/*.npz, test/*.npz, gt_canonical.ply, body.npz and manifest.json
    (and OUT/<outfit>-captured/ with --capture-views). With --betas or --shape random, the subject has
    that shape: the frames carry the betas, the manifest the true betas, body.npz is the shaped body.
    """
    from fite_core.synthetic import SynthConfig, generate
    from fite_core.synthetic.capture import CaptureConfig, capture_outfit

    overrides: dict[str, object] = {}
    if points is not None:
        overrides["points_per_scan"] = points
    if resolution is not None:
        overrides["resolution"] = resolution
    if motion is not None:
        overrides["motion"] = str(motion)
    if rest_frame is not None:
        overrides["rest_frame"] = rest_frame
    if skirt_model is not None:
        overrides["skirt_model"] = skirt_model
    with library_errors():
        config = SynthConfig.from_preset(preset, **overrides)
        shape_betas = parse_betas(betas)
        with progress_bar(show_progress and not as_json) as progress:
            result = generate(
                out,
                outfits,
                frames=frames,
                seed=seed,
                body=body,
                config=config,
                progress=progress,
                betas=shape_betas,
                shape=shape,
            )
            captured = []
            if capture_views:
                noise = capture_noise_mm / 1000.0
                shot = CaptureConfig(views=capture_views, noise=noise, floor=capture_floor, seed=seed)
                for o in result.outfits:
                    dst = Path(o.directory).with_name(f"{Path(o.directory).name}-captured")
                    captured.append(capture_outfit(o.directory, dst, shot, progress=progress))
    summary = {
        "out": str(result.out_dir),
        "config": dataclasses.asdict(config),
        "seed": seed,
        "motion_frames": list(result.motion_frames),
        "betas": None if result.betas is None else list(result.betas),
        "outfits": [
            {
                "name": o.name,
                "train": len(o.train_files),
                "test": len(o.test_files),
                "canonical_vertices": o.canonical_vertices,
                "canonical_faces": o.canonical_faces,
                "directory": str(o.directory),
            }
            for o in result.outfits
        ],
        "captured": [
            {
                "directory": str(c.out_dir),
                "scans": len(c.scans),
                "seen_fraction": min(x.seen_fraction for x in c.scans),
                "interpolated_fraction": max(x.interpolated_fraction for x in c.scans),
            }
            for c in captured
            if c.scans
        ],
    }
    if as_json:
        print_json(summary)
        return
    for o in summary["outfits"]:  # type: ignore[union-attr]
        typer.echo(
            f"{o['name']:>6}: {o['train']} train + {o['test']} test scans, canonical mesh "
            f"{o['canonical_vertices']} vertices / {o['canonical_faces']} faces -> {o['directory']}"
        )
    for c in summary["captured"]:  # type: ignore[union-attr]
        typer.echo(
            f"  captured: {c['scans']} training scans (each camera set saw >= {100 * c['seen_fraction']:.0f}% of "
            f"the surface, <= {100 * c['interpolated_fraction']:.1f}% interpolated) -> {c['directory']}"
        )
