"""The Dockerfile: its install steps are the Makefile's targets (checked against the Makefile's text and
by make itself), it runs the API as api.serve.api_args as a non-root user with a healthcheck, and
every broken variant of it is caught by the checker."""

from __future__ import annotations

import re
import subprocess

import pytest

from tests.deploy.dockerfile_checks import (
    CPU_TORCH_INDEX,
    ROOT,
    check_dockerfile,
    check_dockerignore,
    make_calls,
    parse_dockerfile,
    parse_makefile,
)

DOCKERFILE = (ROOT / "Dockerfile").read_text()
MAKEFILE_TEXT = (ROOT / "Makefile").read_text()
MAKEFILE = parse_makefile(MAKEFILE_TEXT)


def test_the_dockerfile_passes_every_check() -> None:
    assert check_dockerfile(DOCKERFILE, MAKEFILE) == []


def test_the_dockerignore_keeps_environments_outputs_data_and_secrets_out() -> None:
    assert check_dockerignore((ROOT / ".dockerignore").read_text()) == []


def test_the_parser_reads_stages_continuations_and_exec_forms() -> None:
    stages = parse_dockerfile(
        "# comment\nARG X=1\nFROM a:1 AS one\n"
        "RUN --mount=type=cache,target=/c echo a \\\n  # inside\n && make install V=1\n"
        'FROM a:1\nCMD ["python", "-m", "x"]\n'
    )
    assert [(s.image, s.name) for s in stages] == [("a:1", "one"), ("a:1", None)]
    run = stages[0].all("RUN")[0]
    assert run.command == "echo a && make install V=1" and run.line == 4
    assert [(c.targets, c.overrides) for c in make_calls(stages[0])] == [(("install",), {"V": "1"})]
    assert stages[1].all("CMD")[0].exec_form == ["python", "-m", "x"]


def test_the_makefile_parser_finds_the_targets_and_variables_the_dockerfile_uses() -> None:
    assert {"install", "system-deps", "viewer"} <= MAKEFILE.targets
    assert {"TORCH_INDEX", "INSTALL_EXTRAS", "SYSTEM_LIBS", "SYSTEM_BINS"} <= MAKEFILE.variables
    assert MAKEFILE.references("TORCH_INDEX") and not MAKEFILE.references("NO_SUCH_VARIABLE")


def _make_dry_run(*overrides: str) -> str:
    """What `make install` would run (make -n: nothing is executed), with the pyproject out of date."""
    done = subprocess.run(
        ["make", "-n", "-W", "pyproject.toml", "install", *overrides],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    )
    return done.stdout


def test_the_dockerfiles_make_install_is_the_makefiles_pip_steps_with_the_cpu_index() -> None:
    """The image's `make install` line, run through make itself: the same pip lines as on the
    project's machines, torch from PyTorch's CPU index, no dev extras."""
    build = next(s for s in parse_dockerfile(DOCKERFILE) if any("install" in c.targets for c in make_calls(s)))
    call = next(c for c in make_calls(build) if "install" in c.targets)
    image = [line for line in _make_dry_run(*(f"{k}={v}" for k, v in call.overrides.items())).splitlines()]
    local = [line for line in _make_dry_run().splitlines()]
    pip = re.compile(r"pip install")
    image_pip, local_pip = [x for x in image if pip.search(x)], [x for x in local if pip.search(x)]
    assert f".venv/bin/pip install -q torch==2.13.0 --index-url {CPU_TORCH_INDEX}" in image_pip
    assert ".venv/bin/pip install -q -e '.'" in image_pip
    # on the project's machines `make install` is what it always was
    assert ".venv/bin/pip install -q torch==2.13.0" in [x.rstrip() for x in local_pip]
    assert ".venv/bin/pip install -q -e '.[dev]'" in local_pip
    # the same steps otherwise, in the same order
    assert len(image_pip) == len(local_pip) and image_pip[2:] == local_pip[2:]


# Each broken variant of the real Dockerfile, and what the checker must say about it.
BROKEN = [
    ("USER fite\n", "USER root\n", "must not run as root"),
    ("USER fite\n", "", "no USER in the runtime stage"),
    ("useradd --create-home --home-dir /home/fite --uid 10001 --user-group fite", "true", "no RUN creates"),
    ("HEALTHCHECK --interval", "# HEALTHCHECK --interval", "no HEALTHCHECK"),
    ("http://127.0.0.1:8000/healthz", "http://127.0.0.1:8000/", "does not probe /healthz"),
    ("FROM python:3.11-slim-bookworm AS runtime", "FROM python:latest AS runtime", "not pinned"),
    ("FROM python:3.11-slim-bookworm AS runtime", "FROM python:3.12-slim-bookworm AS runtime", "different images"),
    ("make install SYSTEM_LIBS", "make install-everything SYSTEM_LIBS", "'install-everything' is not in the Makefile"),
    ("TORCH_INDEX=https://download.pytorch.org/whl/cpu", "TORCH_URL=https://download.pytorch.org/whl/cpu", "TORCH_URL"),
    ("TORCH_INDEX=https://download.pytorch.org/whl/cpu", "TORCH_INDEX=", "must take torch from"),
    ("INSTALL_EXTRAS= ", "", "dev extras"),
    ("system-deps SYSTEM_BINS= ", "system-deps ", "would install"),
    ("WORKDIR /app\nCOPY . .", "WORKDIR /app\nRUN pip install torch==2.13.0\nCOPY . .", "outside the Makefile"),
    (
        "apt-get install -y -qq --no-install-recommends make \\\n && make -C",
        "apt-get install -y nodejs npm make \\\n && make -C",
        "apt installs",
    ),
    ("COPY --from=build /app /app", "COPY --from=builder /app /app", "names no stage"),
    ('"--host", "0.0.0.0"', '"--host", "127.0.0.1"', "must listen on 0.0.0.0"),
    ("api.http.app:app_from_env", "api.http.app:app_from_nowhere", "has no attribute 'app_from_nowhere'"),
    ('"--no-access-log", ', "", "is not api.serve.api_args"),
    ("PYOPENGL_PLATFORM=osmesa", "PYOPENGL_PLATFORM=egl", "PYOPENGL_PLATFORM=osmesa"),
    ("EXPOSE 8000", "EXPOSE 9000", "EXPOSE"),
    ("-Q animate --pool solo", "-Q animate --pool prefork", "queue 'animate' is not documented"),
]


@pytest.mark.parametrize(("old", "new", "expected"), BROKEN, ids=[b[2] for b in BROKEN])
def test_a_broken_dockerfile_is_caught(old: str, new: str, expected: str) -> None:
    assert old in DOCKERFILE, f"the mutation no longer applies: {old!r}"
    problems = check_dockerfile(DOCKERFILE.replace(old, new, 1), MAKEFILE)
    assert any(expected in p for p in problems), problems


def test_a_one_stage_image_is_caught() -> None:
    text = DOCKERFILE.split("FROM python:3.11-slim-bookworm AS runtime")[0]
    problems = check_dockerfile(text + 'USER fite\nCMD ["python"]\n', MAKEFILE)
    assert any("runtime stage runs `make install`" in p for p in problems), problems
    assert any("one stage only" in p for p in problems), problems


def test_makefile_drift_is_caught() -> None:
    """Renaming the Makefile's variable (or no longer using it in the pip line) breaks the Dockerfile."""
    renamed = parse_makefile(MAKEFILE_TEXT.replace("TORCH_INDEX", "TORCH_WHEELS"))
    assert any("'TORCH_INDEX' is not defined in the Makefile" in p for p in check_dockerfile(DOCKERFILE, renamed))
    unused = parse_makefile(MAKEFILE_TEXT.replace(" $(if $(TORCH_INDEX),--index-url $(TORCH_INDEX))", ""))
    assert any("'TORCH_INDEX' is never used" in p for p in check_dockerfile(DOCKERFILE, unused))
    no_target = parse_makefile(MAKEFILE_TEXT.replace("\nsystem-deps:", "\nsystem-packages:"))
    assert any("'system-deps' is not in the Makefile" in p for p in check_dockerfile(DOCKERFILE, no_target))


def test_a_broken_dockerignore_is_caught() -> None:
    text = (ROOT / ".dockerignore").read_text()
    problems = check_dockerignore(text.replace("**/node_modules\n", "node_modules\n").replace(".venv\n", ""))
    assert any("node_modules" in p for p in problems) and any(".venv" in p for p in problems), problems
    assert any("Makefile" in p for p in check_dockerignore(text + "Makefile\n"))
