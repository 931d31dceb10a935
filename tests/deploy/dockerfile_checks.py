"""Static checks of the image's files (Dockerfile, .dockerignore) against the Makefile and the code.

Docker's daemon cannot run on the project's machines, so these checks keep the Dockerfile honest: its
install steps are the Makefile's own targets (and variables the Makefile defines and uses), it runs
``api.serve.api_args`` as a non-root user with a healthcheck on /healthz. Every check returns a list of
problems (empty: fine), so that the tests can feed it broken text and see it fail.
"""

from __future__ import annotations

import importlib
import importlib.util
import json
import re
import shlex
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

from api.core.queue import QUEUES
from api.serve import api_args, worker_args

ROOT = Path(__file__).resolve().parents[2]

# ---------------------------------------------------------------------------------------------- Makefile


@dataclass(frozen=True)
class Makefile:
    """The targets and variables a Makefile defines (enough to check how the Dockerfile calls it)."""

    text: str
    targets: frozenset[str]
    variables: frozenset[str]
    default_goal: str  # the first rule's first target (what a bare `make` builds)

    def references(self, variable: str) -> bool:
        """Whether ``$(variable)`` (or ``${variable}``) is used anywhere, not only defined."""
        return re.search(rf"\$[({{]{re.escape(variable)}[)}}]", self.text) is not None


_MAKE_VAR = re.compile(r"^(?:export\s+|override\s+)?([A-Za-z_][A-Za-z0-9_]*)\s*(?::=|::=|\?=|\+=|=)(.*)$")
_MAKE_RULE = re.compile(r"^([^\t#=:][^=:]*?)\s*::?(?!=)")


def parse_makefile(text: str) -> Makefile:
    values: dict[str, str] = {}
    rule_lines: list[str] = []
    for line in text.splitlines():
        if line.startswith("\t") or not line.strip() or line.lstrip().startswith("#"):
            continue
        var = _MAKE_VAR.match(line)
        if var:
            values[var.group(1)] = var.group(2).strip()
            continue
        if rule := _MAKE_RULE.match(line):
            rule_lines.append(rule.group(1))

    def expand(word: str) -> str:
        for _ in range(10):
            new = re.sub(r"\$\(([A-Za-z_][A-Za-z0-9_]*)\)", lambda m: values.get(m.group(1), ""), word)
            if new == word:
                break
            word = new
        return word

    targets = [expand(t) for line in rule_lines for t in line.split()]
    goal = next((t for t in targets if t and not t.startswith(".")), "")
    return Makefile(text, frozenset(t for t in targets if t), frozenset(values), goal)


# -------------------------------------------------------------------------------------------- Dockerfile


@dataclass(frozen=True)
class Instruction:
    keyword: str  # upper case
    args: str  # the argument text, continuation lines joined
    line: int  # 1-based line of the keyword

    @property
    def command(self) -> str:
        """The arguments without the instruction's leading flags (``RUN --mount=... cmd``: ``cmd``)."""
        words = self.args.split(" ")
        while words and words[0].startswith("--"):
            words.pop(0)
        return " ".join(words).strip()

    @property
    def exec_form(self) -> list[str] | None:
        """The JSON (exec) form's argv, or None for the shell form."""
        text = self.command
        if text.startswith("["):
            try:
                value = json.loads(text)
            except json.JSONDecodeError:
                return None
            if isinstance(value, list) and all(isinstance(v, str) for v in value):
                return value
        return None


@dataclass
class Stage:
    index: int
    image: str
    name: str | None
    instructions: list[Instruction] = field(default_factory=list)

    def all(self, keyword: str) -> list[Instruction]:
        return [i for i in self.instructions if i.keyword == keyword]


class DockerfileSyntaxError(ValueError):
    pass


def parse_dockerfile(text: str) -> list[Stage]:
    """The stages (``FROM`` ... up to the next ``FROM``) and their instructions."""
    instructions: list[Instruction] = []
    buf: list[str] = []
    start = 0
    for number, raw in enumerate(text.splitlines(), start=1):
        stripped = raw.strip()
        if not buf and (not stripped or stripped.startswith("#")):
            continue
        if buf and stripped.startswith("#"):  # comment lines inside a continuation are dropped
            continue
        if not buf:
            start = number
        if stripped.endswith("\\"):
            buf.append(stripped[:-1])
            continue
        buf.append(stripped)
        joined = " ".join(part.strip() for part in buf if part.strip())
        buf = []
        keyword, _, args = joined.partition(" ")
        if "<<" in args and keyword.upper() in ("RUN", "COPY"):
            raise DockerfileSyntaxError(f"line {start}: heredocs are not supported by this checker")
        instructions.append(Instruction(keyword.upper(), args.strip(), start))
    if buf:
        raise DockerfileSyntaxError(f"line {start}: the file ends inside a line continuation")
    stages: list[Stage] = []
    for ins in instructions:
        if ins.keyword == "FROM":
            words = [w for w in ins.args.split() if not w.startswith("--")]
            name = words[2] if len(words) >= 3 and words[1].upper() == "AS" else None
            stages.append(Stage(len(stages), words[0] if words else "", name))
        elif stages:
            stages[-1].instructions.append(ins)
        elif ins.keyword != "ARG":
            raise DockerfileSyntaxError(f"line {ins.line}: {ins.keyword} before the first FROM")
    return stages


def shell_commands(script: str) -> Iterator[list[str]]:
    """The simple commands of a shell-form RUN (split at ``&&``, ``||``, ``;`` and ``|``)."""
    for part in re.split(r"&&|\|\||;|\|", script):
        try:
            argv = shlex.split(part)
        except ValueError:
            argv = part.split()
        while argv and re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*=.*", argv[0]):  # VAR=value command
            argv = argv[1:]
        if argv:
            yield argv


@dataclass(frozen=True)
class MakeCall:
    targets: tuple[str, ...]
    overrides: dict[str, str]
    line: int


def make_calls(stage: Stage, default_goal: str = "") -> list[MakeCall]:
    """The ``make`` commands of the stage's RUN lines (a bare ``make`` builds ``default_goal``)."""
    calls = []
    for ins in stage.all("RUN"):
        argv_list = [ins.exec_form] if ins.exec_form else list(shell_commands(ins.command))
        for argv in argv_list:
            if Path(argv[0]).name not in ("make", "gmake"):
                continue
            targets, overrides, rest = [], {}, iter(argv[1:])
            for word in rest:
                if word in ("-C", "-f", "--directory", "--file", "-j"):
                    next(rest, None)
                elif word.startswith("-"):
                    continue
                elif "=" in word:
                    key, _, value = word.partition("=")
                    overrides[key] = value
                else:
                    targets.append(word)
            calls.append(MakeCall(tuple(targets) or (default_goal,), overrides, ins.line))
    return calls


def image_tag_problem(image: str) -> str | None:
    """Why an image reference is not pinned (None: it names a tag other than latest, or a digest)."""
    if "@sha256:" in image:
        return None
    last = image.rsplit("/", 1)[-1]
    if ":" not in last:
        return f"image {image!r} has no tag (it means :latest); pin a version"
    tag = last.rsplit(":", 1)[1]
    if tag in ("latest", "") or "$" in tag:
        return f"image {image!r} is not pinned to a version"
    return None


def env_pairs(args: str) -> dict[str, str]:
    """``ENV a=b c=d`` (or the legacy ``ENV a b``)."""
    words = shlex.split(args)
    if words and "=" not in words[0]:
        return {words[0]: " ".join(words[1:])}
    return dict(w.split("=", 1) for w in words if "=" in w)


def flag_value(argv: list[str], flag: str) -> str | None:
    for i, word in enumerate(argv):
        if word == flag and i + 1 < len(argv):
            return argv[i + 1]
        if word.startswith(flag + "="):
            return word.split("=", 1)[1]
    return None


def check_api_command(argv: list[str] | None, where: str) -> list[str]:
    """``argv`` must be ``python`` + :func:`api.serve.api_args` (with its own host, port and worker
    count), listen on every interface, and name a factory that exists."""
    if not argv:
        return [f"{where}: the API command must be in exec (JSON) form"]
    port, workers = flag_value(argv, "--port"), flag_value(argv, "--workers")
    if not (port and port.isdigit() and workers and workers.isdigit()):
        return [f"{where}: the API command {argv} lacks a numeric --port or --workers"]
    problems = []
    host = flag_value(argv, "--host")
    if host != "0.0.0.0":
        problems.append(f"{where}: the API listens on {host!r}; in a container it must listen on 0.0.0.0")
    expected = ["python", *api_args(str(host), int(port), int(workers))]
    if argv != expected:
        problems.append(f"{where}: the API command {argv} is not api.serve.api_args: {expected}")
    problems += check_import_target(str(flag_value(argv, "--factory")), where)
    return problems


def check_import_target(target: str, where: str) -> list[str]:
    """``module:attribute`` (or a bare module) must resolve; modules that import torch are only located."""
    module, _, attr = target.partition(":")
    if not module or importlib.util.find_spec(module) is None:
        return [f"{where}: module {module!r} does not exist"]
    if attr and module.startswith("api."):  # api/ imports without torch (fast)
        if not hasattr(importlib.import_module(module), attr):
            return [f"{where}: {module} has no attribute {attr!r}"]
    return []


PIP_RUNNERS = ("pip", "pip3", "uv", "poetry", "pipx")
NODE_RUNNERS = ("npm", "npx", "node", "yarn", "pnpm", "corepack")
APT_BOOTSTRAP = frozenset({"make"})  # what must be there before the Makefile can run
CPU_TORCH_INDEX = "https://download.pytorch.org/whl/cpu"
BUILD_ONLY_BINS = ("npm", "node", "chromium")


def _installs_outside_make(stage: Stage) -> list[str]:
    problems = []
    for ins in stage.all("RUN"):
        for argv in [ins.exec_form] if ins.exec_form else shell_commands(ins.command):
            prog = Path(argv[0]).name
            if prog in PIP_RUNNERS or (prog.startswith("python") and argv[1:3] == ["-m", "pip"]):
                problems.append(f"line {ins.line}: `{' '.join(argv)}` installs Python packages outside the Makefile")
            if prog in NODE_RUNNERS:
                problems.append(f"line {ins.line}: `{' '.join(argv)}` runs node/npm outside the Makefile")
            if prog in ("apt-get", "apt") and "install" in argv:
                pkgs = {w for w in argv[argv.index("install") + 1 :] if not w.startswith("-")}
                if pkgs - APT_BOOTSTRAP:
                    problems.append(
                        f"line {ins.line}: apt installs {sorted(pkgs - APT_BOOTSTRAP)} outside the Makefile "
                        f"(Debian packages come from `make system-deps`; only {sorted(APT_BOOTSTRAP)} before it)"
                    )
    return problems


def check_dockerfile(text: str, makefile: Makefile) -> list[str]:
    """The Dockerfile's problems (empty: fine)."""
    try:
        stages = parse_dockerfile(text)
    except DockerfileSyntaxError as err:
        return [f"Dockerfile: {err}"]
    if not stages:
        return ["Dockerfile: no FROM"]
    return [*_check_bases(stages), *_check_installs(stages, makefile), *_check_runtime(stages, text)]


def _check_bases(stages: list[Stage]) -> list[str]:
    """Pinned base images, the same for every stage (the venv moves between them), two stages at least."""
    problems = []
    names = {s.name for s in stages if s.name}
    bases = {s.image for s in stages if s.image not in names}
    for stage in stages:
        if stage.image not in names and (problem := image_tag_problem(stage.image)):
            problems.append(f"FROM (stage {stage.index}): {problem}")
    if len(bases) > 1:
        problems.append(f"the stages start from different images {sorted(bases)}; the venv moves between them")
    if len(stages) < 2:
        problems.append("one stage only: the build tools (npm) would stay in the runtime image")
    return problems


def _check_installs(stages: list[Stage], makefile: Makefile) -> list[str]:
    """Installs only through the Makefile's targets and variables: `make install` (CPU torch, no dev
    extras) in a build stage, `make system-deps` without the build tools in the runtime stage, which
    copies the result from the build stage."""
    problems: list[str] = []
    install_stages = []
    for stage in stages:
        problems += _installs_outside_make(stage)
        for call in make_calls(stage, makefile.default_goal):
            for target in call.targets:
                if target not in makefile.targets:
                    problems.append(f"line {call.line}: make target {target!r} is not in the Makefile")
            for var in call.overrides:
                if var not in makefile.variables:
                    problems.append(f"line {call.line}: make variable {var!r} is not defined in the Makefile")
                elif not makefile.references(var):
                    problems.append(f"line {call.line}: make variable {var!r} is never used by the Makefile")
            if "install" in call.targets:
                install_stages.append(stage)
                if call.overrides.get("TORCH_INDEX") != CPU_TORCH_INDEX:
                    problems.append(f"line {call.line}: `make install` must take torch from {CPU_TORCH_INDEX}")
                if call.overrides.get("INSTALL_EXTRAS", "dev") != "":
                    problems.append(f"line {call.line}: the image must not install the dev extras (INSTALL_EXTRAS=)")
    final = stages[-1]
    if not install_stages:
        problems.append("no stage runs `make install` (the install steps must be the Makefile's)")
    if final in install_stages:
        problems.append("the runtime stage runs `make install`: build in an earlier stage and copy the venv")
    final_deps = [c for c in make_calls(final, makefile.default_goal) if "system-deps" in c.targets]
    if not final_deps:
        problems.append("the runtime stage does not run `make system-deps` (OSMesa, libGL)")
    for call in final_deps:
        bins = call.overrides.get("SYSTEM_BINS")
        if bins is None or any(b in bins for b in BUILD_ONLY_BINS):
            problems.append(
                f"line {call.line}: the runtime stage's system-deps would install {BUILD_ONLY_BINS} "
                "(set SYSTEM_BINS= to the runtime's own binaries)"
            )
    names = {s.name for s in stages if s.name}
    for ins in final.all("COPY"):
        src = re.search(r"--from=(\S+)", ins.args)
        if src and src.group(1) not in names:
            problems.append(f"line {ins.line}: COPY --from={src.group(1)} names no stage")
    if not any("--from=" in i.args for i in final.all("COPY")):
        problems.append("the runtime stage copies nothing from the build stage (the venv)")
    return problems


def _check_runtime(stages: list[Stage], text: str) -> list[str]:
    """The runtime stage: PYOPENGL_PLATFORM, a created non-root USER before the CMD, the CMD as
    api.serve.api_args, a HEALTHCHECK on /healthz, the port exposed, the worker commands documented."""
    final = stages[-1]
    problems = []
    env: dict[str, str] = {}
    for ins in final.all("ENV"):
        env.update(env_pairs(ins.args))
    if env.get("PYOPENGL_PLATFORM") != "osmesa":
        problems.append("the runtime stage does not set PYOPENGL_PLATFORM=osmesa")
    cmds = final.all("CMD")
    if not cmds:
        return [*problems, "the runtime stage has no CMD"]
    cmd = cmds[-1]
    users = final.all("USER")
    if not users:
        problems.append("no USER in the runtime stage: the service would run as root")
    else:
        user = users[-1].args.split(":")[0].strip()
        if user in ("root", "0"):
            problems.append(f"USER {user}: the service must not run as root")
        if users[-1].line > cmd.line:
            problems.append("USER comes after CMD")
        runs = " ".join(i.args for i in final.all("RUN"))
        if not user.isdigit() and not re.search(rf"(useradd|adduser)\b[^&;]*\b{re.escape(user)}\b", runs):
            problems.append(f"USER {user}: no RUN creates that user")
    argv = cmd.exec_form
    problems += check_api_command(argv, f"CMD (line {cmd.line})")
    port = flag_value(argv or [], "--port")
    checks = final.all("HEALTHCHECK")
    if not checks or checks[-1].args.upper().startswith("NONE"):
        problems.append("no HEALTHCHECK in the runtime stage")
    elif port and f":{port}/healthz" not in checks[-1].args:
        problems.append(f"the HEALTHCHECK does not probe /healthz on the API's port {port}: {checks[-1].args}")
    exposed = {w.split("/")[0] for i in final.all("EXPOSE") for w in i.args.split()}
    if port and port not in exposed:
        problems.append(f"EXPOSE does not name the API's port {port}")
    comments = [line.lstrip("# ").rstrip() for line in text.splitlines() if line.startswith("#")]
    for queue in QUEUES:
        documented = " ".join(["python", *worker_args(queue, f"{queue}@%h")])
        if documented not in comments:
            problems.append(f"the worker command of queue {queue!r} is not documented as: {documented}")
    return problems


def dockerfile_cmd(text: str) -> list[str] | None:
    cmds = parse_dockerfile(text)[-1].all("CMD")
    return cmds[-1].exec_form if cmds else None


# ----------------------------------------------------------------------------------------- .dockerignore

DOCKERIGNORE_REQUIRED = {
    ".git": ".git/HEAD",
    ".venv": ".venv/bin/python",
    "out": "out/demo/x",
    "node_modules": "api/http/viewer/node_modules/three/package.json",
    "data": "data/x",
    "fite-data": "fite-data/fite.db",
    ".env": ".env",
}


def dockerignore_excludes(patterns: Iterable[str], path: str) -> bool:
    """Docker's rule, for the patterns used here: a pattern matches a path or one of its folders
    (relative to the context root; ``**`` any number of folders; ``!`` re-includes)."""
    parts = path.split("/")
    prefixes = ["/".join(parts[: i + 1]) for i in range(len(parts))]
    excluded = False
    for raw in patterns:
        pat = raw.strip()
        if not pat or pat.startswith("#"):
            continue
        negate = pat.startswith("!")
        pat = pat.lstrip("!").strip("/")
        regex = re.escape(pat).replace(r"\*\*/", "(?:.*/)?").replace(r"\*\*", ".*").replace(r"\*", "[^/]*")
        if any(re.fullmatch(regex, p) for p in prefixes):
            excluded = not negate
    return excluded


def check_dockerignore(text: str) -> list[str]:
    patterns = text.splitlines()
    return [
        f".dockerignore does not exclude {name} (e.g. {example})"
        for name, example in DOCKERIGNORE_REQUIRED.items()
        if not dockerignore_excludes(patterns, example)
    ] + [
        f".dockerignore excludes {keep}, which the image is built from"
        for keep in ("Makefile", "pyproject.toml", "api/http/app.py", "fite_core/data/assets/motions/dance_127f.npz")
        if dockerignore_excludes(patterns, keep)
    ]
