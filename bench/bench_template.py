"""Stage one's pieces: Broyden correspondence search and occupancy-network forward+backward.

Broyden: 8 scans x 5625 posed points (5000 near the posed skeleton + 625 uniform in the
[-1.8, 1.8]³ box) x 9 initialisations, with the 24-joint analytic weight field of the tests
(softmax of squared distances to bone segments) and, when the skinning package can build one,
a trilinear SkinningField grid (128³) holding the same weights: the real query. Network:
forward + backward of a BCE loss on 8 x 5625 points for the presets and a few candidate sizes
(the measurements the ``cpu`` preset was chosen by). Wall seconds on 2 threads (network: median
of 3 runs; Broyden: one run); the network figures also give the process CPU seconds (``cpu_s``)
and the Broyden ones the CPU seconds of a 1-thread run (``cpu_s_one_thread``): steadier than wall
time on a shared machine.
"""

from __future__ import annotations

import logging
import statistics
import time
from collections.abc import Callable

import numpy as np
import torch

from fite_core.template.config import CorrespondenceConfig, NetworkConfig, TemplateConfig
from fite_core.template.correspondence import search_correspondences, skin_with_field
from fite_core.template.network import OccupancyNetwork
from fite_core.train import count_parameters
from testkit.analytic_body import analytic_transforms, analytic_weights, points_near_bones, random_pose

log = logging.getLogger(__name__)

THREADS = 2
REPEATS = 3
BROYDEN_REPEATS = 1  # each run takes tens of seconds on 2 shared cores
BATCH, SURFACE, UNIFORM = 8, 5000, 625
BOX = 1.8
GRID_RESOLUTION = 128
GRID_SIDE, GRID_CENTRE = 2.2, (0.0, -0.15, 0.0)
NETWORK_SIZES = ((4, 128), (5, 128), (6, 128), (8, 128), (5, 192))  # plus the two presets


def _median_wall_and_cpu(fn: Callable[[], object], repeats: int, warmup: int) -> tuple[float, float]:
    """Median wall and process-CPU seconds of ``fn()``: CPU time is steadier on a shared machine."""
    for _ in range(warmup):
        fn()
    wall, cpu = [], []
    for _ in range(repeats):
        w0, c0 = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - w0)
        cpu.append(time.process_time() - c0)
    return statistics.median(wall), statistics.median(cpu)


def _posed_points(transforms: torch.Tensor) -> torch.Tensor:
    g = torch.Generator().manual_seed(0)
    canon = points_near_bones(BATCH * SURFACE, list(range(24)), spread=0.06, seed=1).reshape(BATCH, SURFACE, 3)
    near = skin_with_field(canon, analytic_weights, transforms)
    uniform = (2.0 * torch.rand(BATCH, UNIFORM, 3, generator=g) - 1.0) * BOX
    return torch.cat([near, uniform], 1)


def _grid_field():  # noqa: ANN202 - the skinning package is optional here
    """A SkinningField holding the analytic weights, or None if the skinning package is not ready."""
    try:
        from fite_core.skinning.config import SkinningConfig
        from fite_core.skinning.field import SkinningField
        from fite_core.skinning.grid import GridCube

        cube = GridCube(np.asarray(GRID_CENTRE), GRID_SIDE, GRID_RESOLUTION)
        ax = (np.arange(GRID_RESOLUTION) + 0.5) * cube.spacing
        corner = np.asarray(GRID_CENTRE) - GRID_SIDE / 2
        nodes = np.stack(np.meshgrid(ax, ax, ax, indexing="ij"), -1).reshape(-1, 3) + corner
        with torch.no_grad():
            w = torch.cat([analytic_weights(c) for c in torch.as_tensor(nodes, dtype=torch.float32).split(1 << 18)])
        weights = w.T.reshape(24, GRID_RESOLUTION, GRID_RESOLUTION, GRID_RESOLUTION).numpy().astype(np.float32)
        return SkinningField(weights, cube, "bench", np.zeros(72), SkinningConfig())
    except Exception as err:  # noqa: BLE001 - report and go on
        log.warning("no grid skinning field for the benchmark: %s", err)
        return None


def _broyden_figures(points: torch.Tensor, transforms: torch.Tensor) -> list[dict]:
    figures = []
    field = _grid_field()
    cases = [("analytic", analytic_weights, "bone"), ("analytic", analytic_weights, "finite_difference")]
    if field is not None:
        cases += [("grid128", field.query, "bone"), ("grid128", field.query, "finite_difference")]
    for name, fn, jac in cases:
        cfg = CorrespondenceConfig(jacobian_init=jac)
        out = {}

        def solve(fn=fn, cfg=cfg, out=out) -> None:
            out["c"] = search_correspondences(points, transforms, fn, cfg)

        sec, _ = _median_wall_and_cpu(solve, repeats=BROYDEN_REPEATS, warmup=0)
        torch.set_num_threads(1)  # one thread: its CPU time is the steadiest figure of the work
        try:
            _, cpu_one_thread = _median_wall_and_cpu(solve, repeats=1, warmup=0)
        finally:
            torch.set_num_threads(THREADS)
        c = out["c"]
        figures.append(
            {
                "name": f"template.broyden.{name}.{jac}",
                "value": round(sec, 2),
                "unit": "s",
                "cpu_s_one_thread": round(cpu_one_thread, 2),
                "points": BATCH * (SURFACE + UNIFORM),
                "inits": cfg.num_inits,
                "valid_fraction": round(float(c.valid.float().mean()), 3),
                "mean_steps": round(float(c.steps.float().mean()), 2),
                "points_with_candidate": round(float(c.has_candidate.float().mean()), 4),
                "threads": torch.get_num_threads(),
            }
        )
    return figures


def _network_seconds(config: NetworkConfig, points: torch.Tensor, pose: torch.Tensor) -> tuple[float, float, int]:
    torch.manual_seed(0)
    net = OccupancyNetwork(config)
    labels = (torch.rand(points.shape[:2]) > 0.5).float()

    def step() -> None:
        net.zero_grad()
        loss = torch.nn.functional.binary_cross_entropy_with_logits(net(points, pose), labels)
        loss.backward()

    return (*_median_wall_and_cpu(step, repeats=REPEATS, warmup=1), count_parameters(net))


def _network_figures(points: torch.Tensor, pose: torch.Tensor) -> list[dict]:
    figures = []
    sizes = {
        f"{layers}x{width}": NetworkConfig(hidden_layers=layers, width=width, skip_layer=(layers + 1) // 2)
        for layers, width in NETWORK_SIZES
    }
    sizes["preset_cpu"] = TemplateConfig.preset("cpu").network
    sizes["preset_paper"] = TemplateConfig.preset("paper").network
    for name, cfg in sizes.items():
        sec, cpu, params = _network_seconds(cfg, points, pose)
        figures.append(
            {
                "name": f"template.net_fwd_bwd.{name}",
                "value": round(sec, 3),
                "unit": "s",
                "cpu_s": round(cpu, 3),
                "points": int(points.shape[0] * points.shape[1]),
                "parameters": params,
                "layers": cfg.hidden_layers,
                "width": cfg.width,
                "threads": torch.get_num_threads(),
            }
        )
    return figures


def run() -> list[dict]:
    threads = torch.get_num_threads()
    torch.set_num_threads(THREADS)
    try:
        pose = random_pose(BATCH, std=0.3, seed=0)
        transforms = analytic_transforms(pose)
        points = _posed_points(transforms)
        return _network_figures(points, pose) + _broyden_figures(points, transforms)
    finally:
        torch.set_num_threads(threads)
