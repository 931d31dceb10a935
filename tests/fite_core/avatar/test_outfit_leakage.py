"""Outfits trained together do not leak into each other (issue 17, item 1).

Every stage-two batch holds every outfit in equal shares (fite_core.avatar.batches, ``every_outfit``).
When stage two trained one outfit per step in turn, BatchNorm's running statistics and Adam's moments
followed whichever outfit came last, and a tight outfit trained beside a skirt and a dress scored up to
3x worse on its held-out scans than the same outfit trained alone (120 tiny steps, batch 2: pop 5.37
alone vs 16.5 beside x1e-5, +208%; fite 5.13 vs 5.76, +12%).

Measured since (tight alone / beside skirt and dress, held-out Chamfer x1e-5, tiny preset, 120 steps,
one torch thread; "seeds" are the training's seed, the data are the same):

- the reference's sampling (``frames``: one shuffled dataset of every outfit's scans, batch 2, so
  tight is missing from about 2 batches in 5): pop 5.39 / 6.66 (+24%), fite 5.17 / 5.60 (+8%);
- every outfit in every batch, batch 2 raised to the 3 outfits (one scan of each a step): pop 5.47 /
  6.02 (+10%), fite beside 5.21;
- batch 6 (two scans of each outfit a step; alone: its 4 scans): pop +5.5% / +16.5% / +8.9% over
  seeds 0 / 1 / 2 (alone 5.39 / 5.32 / 5.39), fite +5.0% / +5.6% / +0.8% (alone 5.06 / 5.04 / 5.10);
- batch 12, what this test runs: every training scan of every outfit in every step, so tight gets
  exactly the scans beside the others that it gets alone and what is left is the leak through the
  shared networks, not the split of the budget: pop 5.84 / 5.64 / 5.87 (+8.5% / +6.0% / +8.8%), fite
  5.07 / 5.12 / 5.18 (+0.2% / +1.5% / +1.6%). With one outfit per step in turn (the old loop, at
  batch 12, seed 0) pop's tight is 9.20 (+71%) and its case fails; fite's is 5.50 (+8.7%), within the
  bound (its templates tell the outfits apart).

pop's outfits share identical points and position maps, so only their learned codes tell them apart;
fite's templates differ. What did not close pop's gap at batch 6, seed 1 (6.20 beside): the codes'
L2 regulariser on the raw codes as POP has it instead of the interpolated rows (6.04), no geometric
regulariser (6.17), a learned per-outfit offset added to every row (zero-init 5.88, N(0, 1) 5.85,
N(0, 0.01) 6.11), all against 5.32 alone. Measured with ``frames`` before (pop, seed 0: 5.39 / 6.66):
the codes' learning rate x10 (+22%), a decoder twice as wide (+23%), BatchNorm recalibrated over an
epoch (+22%), GroupNorm (5.78 / 6.49, alone 7% worse), no normalisation (5.99 / 11.68), codes
initialised at std 0.1 (5.45 / 8.57).
"""

from __future__ import annotations

from dataclasses import dataclass

import pytest
import torch

from fite_core.avatar.config import AvatarTrainConfig
from fite_core.avatar.posing import Skeleton
from fite_core.avatar.train import AvatarTrainTask, entries_from_templates, train_avatar
from fite_core.body.canonical import canonical_pose
from fite_core.eval.baselines import train_pop_baseline
from fite_core.eval.run import OutfitTestSet, evaluate_avatar, load_test_set
from testkit.stage2 import Stage2Data, make_stage2_data, standin_template
from tests.fite_core.avatar.avatar_fixtures import single_thread

OUTFITS = ("tight", "skirt", "dress")
FRAMES = 8  # 4 training and 4 held-out scans per outfit
POINTS = 1000
STEPS = 120  # enough for the round-robin leak to show (30 were not)
BATCH = 12  # every training scan of every outfit in every step (alone: tight's 4 scans): see the docstring
TOLERANCE = {"fite": 0.10, "pop": 0.10}  # the bound for both
MODES_TOLERANCE = 0.05  # the bound on BatchNorm's train/eval-mode agreement


@pytest.fixture(scope="module")
def three_outfits(tmp_path_factory: pytest.TempPathFactory) -> Stage2Data:
    return make_stage2_data(tmp_path_factory.mktemp("leak"), OUTFITS, FRAMES, num_points=POINTS)


@pytest.fixture(scope="module")
def tight_test(three_outfits: Stage2Data) -> list[OutfitTestSet]:
    return [load_test_set(three_outfits.dirs[0])]


@dataclass(frozen=True)
class _Trained:
    chamfer: float  # tight's held-out Chamfer x1e-5
    modes: float  # BatchNorm: eval-mode / train-mode Chamfer on the training batches


def _train_tight(method: str, data: Stage2Data, count: int, tests: list[OutfitTestSet]) -> _Trained:
    cfg = AvatarTrainConfig.preset("tiny", steps=STEPS, batch_size=BATCH)
    with single_thread():
        if method == "fite":
            avatar = train_avatar(data.scans[:count], data.templates[:count], cfg, data.body).avatar
        else:
            avatar = train_pop_baseline(data.scans[:count], cfg, data.body, POINTS).avatar
        cell = evaluate_avatar(avatar, tests, ["fite"], config="points").cell("fite", "tight")
    assert cell is not None
    return _Trained(chamfer=cell.chamfer_scaled, modes=avatar.summary["batchnorm"]["ratio"])


@pytest.mark.slow
@pytest.mark.parametrize("method", ["fite", "pop"])
def test_tight_trained_beside_skirt_and_dress_scores_as_tight_alone(method, three_outfits, tight_test):
    """The issue's bound for both methods; and BatchNorm's two modes agree within 5% on the three outfits'
    training batches (measured: within 1% for both; 6.8% for pop with the old round robin)."""
    alone = _train_tight(method, three_outfits, 1, tight_test).chamfer
    trained = _train_tight(method, three_outfits, 3, tight_test)
    beside = trained.chamfer
    tol = TOLERANCE[method]
    assert abs(trained.modes - 1.0) <= MODES_TOLERANCE, f"{method}: eval/train-mode Chamfer {trained.modes:.3f}"
    assert abs(beside - alone) <= tol * alone, f"{method}: tight alone {alone:.3f}, beside {beside:.3f} x1e-5"


@pytest.mark.parametrize("sampling, batch_size", [("every_outfit", 2), ("frames", 2)])
def test_every_batch_holds_every_outfit_and_their_features_all_learn(three_outfits, sampling, batch_size):
    """The default sampling puts every outfit in every batch (the tiny preset's batch 2 raised to the 3
    outfits), so every outfit's features get a gradient at every step; the reference's ``frames`` leaves
    an outfit out of some batches, and its features then get none."""
    data = three_outfits
    cfg = AvatarTrainConfig.preset("tiny", steps=4, batch_size=batch_size, outfit_sampling=sampling)
    skeleton = Skeleton.from_body(data.body, canonical_pose())
    with single_thread():
        entries = entries_from_templates(data.scans, data.templates, cfg.net.geom_dim)
        task = AvatarTrainTask(data.scans, entries, skeleton, cfg)
        for step in range(4):
            batch = task.batch(step)
            assert task.batch(step) == batch  # a pure function of (seed, step): a resumed run repeats it
            task.optimizer.zero_grad(set_to_none=True)
            task.compute_loss(step).total.backward()
            grads = {name: task.geom.features[name].grad for name in OUTFITS}
            in_batch = {OUTFITS[it.outfit] for it in batch}
            if sampling == "every_outfit":
                assert len(batch) == 3 and in_batch == set(OUTFITS)
            for name in OUTFITS:
                touched = grads[name] is not None and bool(torch.any(grads[name] != 0))
                assert touched == (name in in_batch), name


def test_outfits_of_different_sizes_share_a_batch(three_outfits):
    data = three_outfits
    small = standin_template(data.dirs[0], data.body, num_points=400)
    cfg = AvatarTrainConfig.preset("tiny", steps=3, batch_size=4, points_per_step=None)
    with single_thread():
        result = train_avatar(data.scans[:2], [small, data.templates[1]], cfg, data.body)
    assert result.train.steps_done == 3 and torch.isfinite(torch.tensor(result.train.final_loss))
    assert result.avatar.outfit("skirt").num_points == POINTS and result.avatar.outfit("tight").num_points == 400


def test_batchnorm_modes_are_measured_and_left_as_they_were(three_outfits):
    """The training batches' Chamfer in train mode (batch statistics) and eval mode (running statistics),
    recorded in the avatar's summary; measuring changes nothing of the trained networks."""
    from fite_core.avatar.diagnostics import mode_agreement

    data = three_outfits
    cfg = AvatarTrainConfig.preset("tiny", steps=6)
    skeleton = Skeleton.from_body(data.body, canonical_pose())
    with single_thread():
        result = train_avatar(data.scans, data.templates, cfg, data.body)
        entries = entries_from_templates(data.scans, data.templates, cfg.net.geom_dim)
        task = AvatarTrainTask(data.scans, entries, skeleton, cfg)
        before = {k: v.clone() for k, v in task.model.state_dict().items()}
        agreement = mode_agreement(task, batches=3)
    bn = result.avatar.summary["batchnorm"]
    # 12 scans, batch 2 raised to the 3 outfits: 4 batches per epoch
    assert bn["batches"] == 4 and bn["train_mode"] > 0 and bn["eval_mode"] > 0
    assert bn["ratio"] == pytest.approx(bn["eval_mode"] / bn["train_mode"])
    assert agreement.batches == 3 and agreement.train_mode > 0
    assert task.model.training  # the mode it was in
    after = task.model.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before)  # running statistics restored


def test_recalibrated_batchnorm_statistics_are_the_mean_over_the_training_batches(three_outfits):
    """Precise BatchNorm: after recalibration a layer's running mean is the mean of its batch means over
    the batches given; nothing else of the model changes and the momenta are restored."""
    from fite_core.avatar.batchnorm import batchnorm_layers, recalibrate_batchnorm

    data = three_outfits
    cfg = AvatarTrainConfig.preset("tiny", steps=2)
    skeleton = Skeleton.from_body(data.body, canonical_pose())
    with single_thread():
        entries = entries_from_templates(data.scans, data.templates, cfg.net.geom_dim)
        task = AvatarTrainTask(data.scans, entries, skeleton, cfg)
        layer = task.model.decoder.trunk[1][1]
        assert isinstance(layer, torch.nn.BatchNorm1d)
        seen: list[torch.Tensor] = []
        hook = layer.register_forward_hook(lambda _m, inp, _out: seen.append(inp[0].mean(0)))
        with torch.no_grad():
            for step in range(3):
                task.forward(task.step_batch(step))
        hook.remove()
        weights = {
            k: v.clone() for k, v in task.model.state_dict().items() if "running_" not in k and "num_batches" not in k
        }
        assert recalibrate_batchnorm(task, batches=3) == 3
    assert torch.allclose(layer.running_mean, torch.stack(seen).mean(0), atol=1e-6)
    assert all(m.momentum == 0.1 for m in batchnorm_layers(task.model)) and task.model.training
    assert all(torch.equal(v, task.model.state_dict()[k]) for k, v in weights.items())


def test_recalibration_is_a_checked_switch_and_runs_one_epoch_by_default(three_outfits):
    from dataclasses import replace

    from fite_core.avatar.batchnorm import batchnorm_layers, recalibrate_batchnorm
    from fite_core.avatar.decoder import ShapeDecoder
    from fite_core.errors import InvalidInputError

    with pytest.raises(InvalidInputError, match="recalibrate_batchnorm"):
        AvatarTrainConfig.preset("tiny", recalibrate_batchnorm="yes")
    assert AvatarTrainConfig.preset("tiny").recalibrate_batchnorm is False
    cfg = AvatarTrainConfig.preset("tiny", steps=2, recalibrate_batchnorm=True)
    group = replace(cfg.net.decoder, normalization="group")
    assert batchnorm_layers(ShapeDecoder(group, cfg.net.pose_dim, cfg.net.geom_dim, True)) == []
    data = three_outfits
    skeleton = Skeleton.from_body(data.body, canonical_pose())
    with single_thread():
        entries = entries_from_templates(data.scans[:1], data.templates[:1], cfg.net.geom_dim)
        task = AvatarTrainTask(data.scans[:1], entries, skeleton, cfg)
        assert recalibrate_batchnorm(task) == 2  # one epoch: 4 training scans, batch 2
