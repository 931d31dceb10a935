"""Decompression bombs at the scan upload's intake, measured in a child process (issue 18, finding 4).

The bomb of the issue: a 2 MB npz with three 700 MiB arrays of zeros under unknown key names. Each case
runs the intake (api/http/scan_intake.read_scans, what POST /v1/outfits/{id}/scans calls) in a fresh Python
whose peak resident memory is measured from its resident size just before (Linux: the peak is reset
through ``/proc/self/clear_refs`` and read as ``VmHWM``): a refusal must cost under 100 MB.
A control case that does inflate shows the measurement sees it.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tests.bombs import stored_zip, zero_npz

ROOT = Path(__file__).resolve().parents[2]
BOUND = 100 * 2**20
CHILD = r"""
import json, shutil, sys, tempfile
from pathlib import Path
import numpy as np
from api.http.errors import ApiError
from api.http.scan_intake import read_scans

def proc_status(field):
    for line in open("/proc/self/status"):
        if line.startswith(field + ":"):
            return int(line.split()[1]) * 1024  # kB
    raise LookupError(field)

def intake(path, name):
    with tempfile.TemporaryDirectory() as work:
        copy = Path(work) / ("upload" + path.suffix)
        shutil.copyfile(path, copy)
        try:
            read_scans({"file": (copy, name)}, Path(work), 512 * 2**20, None)
        except ApiError as err:
            return err.status, err.detail
    return None, None

src, name, mode = Path(sys.argv[1]), sys.argv[2], sys.argv[3]
warm = Path(tempfile.mkdtemp()) / "warm.npz"
np.savez(warm, pose=np.zeros(72))
intake(warm, "warm.npz")  # every lazy import done before the measurement
with open("/proc/self/clear_refs", "w") as fh:
    fh.write("5")  # the peak (VmHWM) starts again from the resident size now
before = proc_status("VmRSS")
if mode == "control":
    from fite_core.data.npz import read_npz
    from fite_core.data import npz
    npz.MAX_RATIO = 1e9
    status, detail = 200, str(read_npz(src, "x").arrays["a"].shape)
else:
    status, detail = intake(src, name)
print(json.dumps({"status": status, "detail": detail, "grew": proc_status("VmHWM") - before}))
"""


def run_child(path: Path, name: str, mode: str = "intake") -> dict:
    done = subprocess.run(
        [sys.executable, "-c", CHILD, str(path), name, mode],
        cwd=ROOT,
        env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"},
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    return json.loads(done.stdout.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def bomb(tmp_path_factory) -> Path:
    return zero_npz(tmp_path_factory.mktemp("bombs") / "bomb.npz", ("blob_a", "blob_b", "blob_c"), mib=700)


def test_the_issues_bomb_is_refused_in_bounded_memory(bomb: Path) -> None:
    assert bomb.stat().st_size < 3 * 2**20
    got = run_child(bomb, "bomb.npz")
    assert got["status"] == 422 and "not keys of this format" in got["detail"], got
    assert got["grew"] < BOUND, got


def test_the_bomb_inside_a_scan_zip_is_refused_in_bounded_memory(bomb: Path, tmp_path: Path) -> None:
    """Stored (not compressed) in the zip, the npz passes the zip's own ratio check; its members do not."""
    nested = stored_zip(tmp_path / "scans.zip", {"frame_000.npz": bomb})
    got = run_child(nested, "scans.zip")
    assert got["status"] == 422 and "frame_000.npz" in got["detail"], got
    assert got["grew"] < BOUND, got


def test_a_bomb_under_a_scans_own_keys_is_refused_in_bounded_memory(tmp_path: Path) -> None:
    extra = {"pose": np.zeros(72, np.float32), "transl": np.zeros(3, np.float32), "scan_f": np.zeros((4, 3), np.int32)}
    path = zero_npz(tmp_path / "scan.npz", ("scan_v", "scan_pc", "scan_n"), mib=700, extra=extra)
    got = run_child(path, "scan.npz")
    assert got["status"] == 422 and "decompression bomb" in got["detail"], got
    assert got["grew"] < BOUND, got


def test_the_measurement_sees_an_inflated_member(tmp_path: Path) -> None:
    """The control: reading a 200 MiB member with the caps off grows the child's peak by about that much."""
    path = zero_npz(tmp_path / "control.npz", ("a",), mib=200)
    got = run_child(path, "control.npz", mode="control")
    assert got["grew"] > 150 * 2**20, got
