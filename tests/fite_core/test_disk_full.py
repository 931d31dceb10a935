"""A full disk is recognised however a library wraps it: ``is_disk_full`` and the atomic torch save."""

from __future__ import annotations

import errno
from pathlib import Path

import pytest
import torch

from fite_core.atomic import save_torch_atomic, torch_save
from fite_core.errors import is_disk_full

DEV_FULL = Path("/dev/full")  # every write fails with ENOSPC
needs_dev_full = pytest.mark.skipif(not DEV_FULL.exists(), reason="/dev/full (Linux) is needed")


def _wrapped(inner: BaseException, how: str) -> BaseException:
    try:
        try:
            raise inner
        except BaseException as err:
            if how == "cause":
                raise RuntimeError("wrapped") from err
            raise RuntimeError("while handling")  # noqa: B904 (the implicit context is what is tested)
    except RuntimeError as outer:
        return outer


@pytest.mark.parametrize("code", [errno.ENOSPC, errno.EDQUOT])
@pytest.mark.parametrize("how", ["bare", "cause", "context"])
def test_full_disk_and_quota_are_recognised_through_causes_and_contexts(code: int, how: str) -> None:
    err = OSError(code, "full")
    assert is_disk_full(err if how == "bare" else _wrapped(err, how))


@pytest.mark.parametrize(
    "err",
    [OSError(errno.EACCES, "denied"), FileNotFoundError("x"), RuntimeError("unexpected pos 576 vs 534"), ValueError()],
)
def test_other_errors_are_not_a_full_disk(err: BaseException) -> None:
    assert not is_disk_full(err) and not is_disk_full(_wrapped(err, "cause"))


def test_a_cycle_of_contexts_ends() -> None:
    a, b = RuntimeError("a"), RuntimeError("b")
    a.__context__, b.__context__ = b, a
    assert not is_disk_full(a)


@needs_dev_full
@pytest.mark.parametrize("buffering", [0, -1])
def test_torch_save_raises_the_operating_systems_error(buffering: int) -> None:
    """Through a buffered file object torch.save raises ``RuntimeError: ... unexpected pos`` with the
    ENOSPC only as its context; torch_save raises an OSError (ENOSPC) either way."""
    fh = open(DEV_FULL, "wb", buffering=buffering)  # noqa: SIM115 (closed below, where it fails too)
    try:
        with pytest.raises(OSError) as caught:
            torch_save({"weights": torch.zeros(100_000)}, fh)
    finally:
        try:
            fh.close()
        except OSError:
            pass  # the buffer's rest cannot be written either
    assert caught.value.errno == errno.ENOSPC and not isinstance(caught.value, RuntimeError)
    assert is_disk_full(caught.value)


def test_save_torch_atomic_writes_a_loadable_file_and_leaves_no_temporary(tmp_path: Path) -> None:
    target = save_torch_atomic(tmp_path / "m.pt", {"w": torch.arange(5)})
    assert torch.equal(torch.load(target, weights_only=True)["w"], torch.arange(5))
    assert [p.name for p in tmp_path.iterdir()] == ["m.pt"]


def test_a_failed_atomic_save_leaves_nothing(tmp_path: Path) -> None:
    class NotPlain:
        pass

    with pytest.raises(Exception):  # noqa: B017 (torch's pickler raises its own kinds)
        save_torch_atomic(tmp_path / "m.pt", {"w": torch.zeros(1), "x": lambda: NotPlain()})
    assert list(tmp_path.iterdir()) == []
