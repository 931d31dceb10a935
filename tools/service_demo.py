"""`make demo`: the main job through the service, as a user's script would do it.

Starts `fite serve` (API, a worker per queue, an embedded Redis), makes synthetic skirt scans
(`fite synth`), uploads them with the Python client, trains the template (stage one) and the
avatar (stage two) with short cpu-preset runs, animates the built-in dance, downloads its frames
and stops the service. With ``--bare`` (``make demo BARE=1``) the scans go up as bare meshes (PLY, no
fits, in Z-up millimetres as a scanner might give them), a registration job finds their fits and
the subject's shape, and training goes on from those.
Only the demo's own steps and progress are printed: the service's logs go to
files under its data dir (``service/logs/``), its banner to ``serve.out``, and only its warnings and
errors reach the console.
"""

from __future__ import annotations

import argparse
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

from api.client import FiteClient
from api.serve import wait_until_ok


def fite(*args: str) -> list[str]:
    return [str(Path(sys.executable).with_name("fite")), *args]


class ProgressPrinter:
    def __init__(self, label: str) -> None:
        self.label = label
        self.last = None
        self.t0 = time.monotonic()

    def __call__(self, job: dict) -> None:
        p = job["progress"]
        key = (job["state"], p["stage"], p["step"])
        if key == self.last:
            return
        self.last = key
        step = f" {p['step']}/{p['total']}" if p["total"] else ""
        loss = f" loss {p['loss']:.4g}" if p["loss"] is not None else ""
        eta = f" eta {p['eta_s']:.0f}s" if p["eta_s"] is not None else ""
        stage = p["stage"] or ""
        print(
            f"  [{time.monotonic() - self.t0:6.1f}s] {self.label}: {job['state']} {stage}{step}{loss}{eta}", flush=True
        )


def bare_meshes(scans: list[Path], out: Path) -> list[Path]:
    """Each scan's mesh alone as a PLY in Z-up millimetres (its fit left out)."""
    import numpy as np
    import trimesh

    from fite_core.data.axes import Z_UP_TO_Y_UP

    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for path in scans:
        with np.load(path) as d:
            verts = d["scan_v"] @ Z_UP_TO_Y_UP * 1000.0  # Y-up metres -> Z-up millimetres
            faces = d["scan_f"]
        target = out / f"{path.stem}.ply"
        trimesh.Trimesh(verts, faces, process=False).export(target)
        paths.append(target)
    return paths


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--out", type=Path, default=Path("out/demo"))
    parser.add_argument("--steps", type=int, default=300, help="optimizer steps of each stage")
    parser.add_argument("--frames", type=int, default=24, help="synthetic frames (half are training scans)")
    parser.add_argument("--port", type=int, default=8123)
    parser.add_argument("--bare", action="store_true", help="upload bare meshes (no fits) and register them first")
    parser.add_argument("--register-preset", default="default", help="registration preset with --bare: default | fast")
    args = parser.parse_args()
    t_start = time.monotonic()
    out: Path = args.out
    data_dir = out / "service"
    shutil.rmtree(data_dir, ignore_errors=True)
    synth = out / "data"
    if not (synth / "skirt" / "train").is_dir():
        print("== making synthetic skirt scans (fite synth)", flush=True)
        subprocess.run(
            fite("synth", str(synth), "--outfits", "skirt", "--frames", str(args.frames), "--seed", "0"), check=True
        )
    env = {k: v for k, v in os.environ.items() if k not in ("REDIS_URL", "DATABASE_URL")}
    url = f"http://127.0.0.1:{args.port}"
    print(f"== starting the service (fite serve on {url}, embedded Redis, data and logs in {data_dir})", flush=True)
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "serve.out", "wb") as banner:  # its banner; its warnings and errors stay on the console
        serve = subprocess.Popen(
            fite("serve", "--port", str(args.port), "--data-dir", str(data_dir)), env=env, stdout=banner
        )
    try:
        try:
            wait_until_ok(url + "/readyz", [("fite serve", serve)], timeout_s=120, poll_s=0.5)
        except RuntimeError as err:
            raise SystemExit(f"the service did not start: {err}") from None
        with FiteClient(url, timeout=120) as c:
            subject = c.create_subject("demo")
            outfit = c.create_outfit(subject["id"], "skirt")
            scans = sorted((synth / "skirt" / "train").glob("*.npz"))
            if args.bare:
                meshes = bare_meshes(scans, out / "bare")
                print(f"== uploading {len(meshes)} bare meshes (no fits; Z-up millimetres)", flush=True)
                for path in meshes:
                    c.upload_bare_scan(outfit["id"], path, units="mm", up="z")
                print(f"== registration: fits and shape of the bare scans ({args.register_preset} preset)", flush=True)
                job = c.start_registration(subject["id"], preset=args.register_preset)
                job = c.wait(job["id"], on_progress=ProgressPrinter("register"), poll_s=2)
                for scan in c.scans(outfit["id"]):
                    r = scan["residuals"] or {}
                    print(
                        f"  {scan['filename']}: {scan['fit']}, scan-to-body median "
                        f"{r.get('scan_to_body_median_mm')} mm, {r.get('outside_mean_mm')} mm outside on average, "
                        f"fit check {r.get('fit_check')}",
                        flush=True,
                    )
            else:
                print(f"== uploading {len(scans)} training scans", flush=True)
                for path in scans:
                    c.upload_scan(outfit["id"], path)
            print(f"== stage one: the skirt's template ({args.steps} steps; the skinning field first)", flush=True)
            job = c.start_template(outfit["id"], preset="cpu", steps=args.steps)
            c.wait(job["id"], on_progress=ProgressPrinter("template"), poll_s=2)
            print(f"== stage two: the avatar ({args.steps} steps)", flush=True)
            job = c.start_avatar(subject["id"], [outfit["id"]], preset="cpu", steps=args.steps)
            job = c.wait(job["id"], on_progress=ProgressPrinter("avatar"), poll_s=2)
            avatar_id = job["target_id"]
            print("== animating the built-in dance", flush=True)
            job = c.wait(c.start_animation(avatar_id, "skirt")["id"], on_progress=ProgressPrinter("dance"), poll_s=1)
            frames_dir = out / "dance"
            shutil.rmtree(frames_dir, ignore_errors=True)
            paths = c.download_frames(job["target_id"], frames_dir)
    finally:
        print("== stopping the service", flush=True)
        serve.send_signal(signal.SIGINT)
        try:
            serve.wait(timeout=60)
        except subprocess.TimeoutExpired:
            serve.kill()
    minutes = (time.monotonic() - t_start) / 60
    print(f"demo done in {minutes:.1f} min: {len(paths)} frames (binary PLY, x y z nx ny nz) in {frames_dir}/")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
