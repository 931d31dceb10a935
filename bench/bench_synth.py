"""Synthetic data-set figures: wall time of ``fite synth OUT --outfits tight,skirt,dress --frames 24
--seed 0`` (median of a few runs of the real command, start-up included; the issue's budget is 60 s
on 2 cores), a per-stage breakdown of one in-process run, and the canonical mesh sizes."""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from fite_core.progress import Progress, ProgressEvent
from fite_core.synthetic import generate

OUTFITS = "tight,skirt,dress"
FRAMES = 24
SEED = 0
REPEATS = 3
BUDGET_S = 60.0


def _cli_seconds(out: Path) -> float:
    cmd = [sys.executable, "-m", "fite_core.cli.main", "synth", str(out), "--outfits", OUTFITS]
    cmd += ["--frames", str(FRAMES), "--seed", str(SEED), "--no-progress"]
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, capture_output=True)
    return time.perf_counter() - t0


def _stage_seconds(out: Path) -> dict[str, float]:
    """Seconds spent in each progress stage of one in-process run."""
    first: dict[str, float] = {}
    last: dict[str, float] = {}
    previous = [time.perf_counter()]

    def on_event(ev: ProgressEvent) -> None:
        now = time.perf_counter()
        if ev.stage not in first:  # a stage starts when the one before it reported last
            first[ev.stage] = previous[0]
        last[ev.stage] = previous[0] = now

    generate(out, OUTFITS, frames=FRAMES, seed=SEED, progress=Progress(callback=on_event))
    return {stage: last[stage] - first[stage] for stage in first}


def run() -> list[dict]:
    figures: list[dict] = []
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "s"
        times = [_cli_seconds(out) for _ in range(REPEATS)]
        figures.append(
            {
                "name": "synth.cli_3outfits_24frames",
                "value": round(statistics.median(times), 2),
                "unit": "s",
                "runs_s": [round(t, 2) for t in times],
                "budget_s": BUDGET_S,
                "cpus": os.cpu_count(),
                "command": f"fite synth OUT --outfits {OUTFITS} --frames {FRAMES} --seed {SEED}",
            }
        )
        for stage, sec in _stage_seconds(Path(tmp) / "staged").items():
            figures.append({"name": f"synth.stage.{stage.removeprefix('synth.')}", "value": round(sec, 2), "unit": "s"})
        for outfit in OUTFITS.split(","):
            manifest = json.loads((out / outfit / "manifest.json").read_text())
            mesh = manifest["canonical_mesh"]
            figures.append(
                {
                    "name": f"synth.canonical_faces.{outfit}",
                    "value": mesh["faces"],
                    "unit": "faces",
                    "vertices": mesh["vertices"],
                    "points_per_scan": manifest["points_per_scan"],
                }
            )
    return figures
