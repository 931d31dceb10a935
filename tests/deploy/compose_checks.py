"""Static checks of docker-compose.yml and .env.example against the code they deploy.

The variables the FITE services set must be settings of ``api.core.settings.Settings`` (names derived from
its fields, prefix and aliases, so a renamed setting breaks the check), read by the settings class
itself as the processes would, and agree with the other services (Redis's password, PostgreSQL's
user and database, the S3 store's port and identity). The commands are ``api.serve``'s own command
lines on ``api.core.queue``'s queues. Every check returns a list of problems (empty: fine).
"""

from __future__ import annotations

import ast
import importlib
import os
import re
import shlex
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import Any
from unittest import mock
from urllib.parse import urlsplit

import yaml
from pydantic import AliasChoices, AliasPath

from api.core.queue import QUEUES
from api.core.settings import Settings, SettingsError, load_settings
from api.serve import worker_args
from tests.deploy.dockerfile_checks import (
    ROOT,
    check_api_command,
    check_import_target,
    dockerfile_cmd,
    flag_value,
    image_tag_problem,
)

# The deployment's parts, by the service names the README and the tests use.
SERVICES = {
    "api": "the API",
    "worker-train": "the training worker",
    "worker-animate": "the animation worker",
    "worker-pose": "the pose worker (posing on demand)",
    "redis": "Redis (broker)",
    "postgres": "PostgreSQL (metadata)",
    "s3": "the S3-compatible artefact store",
}
FITE_PROCESSES = ("api", "worker-train", "worker-animate", "worker-pose")
WORKERS = ("worker-train", "worker-animate", "worker-pose")
BACKING = ("redis", "postgres", "s3")
STATEFUL_MOUNTS = {"redis": "/data", "postgres": "/var/lib/postgresql/data", "s3": "/data"}
# Settings every deployed FITE process must be given (field names of api.core.settings.Settings): a
# renamed field makes the check fail, and so does a deployment that leaves one to its default.
DEPLOYMENT_SETTINGS = (
    "data_dir",
    "database_url",
    "redis_url",
    "store",
    "s3_bucket",
    "s3_endpoint_url",
    "s3_region",
    "auth_mode",
    "webhook_secret",
)
# Variables that are read by libraries, not by the settings class (each with its reader).
THIRD_PARTY_ENV = {
    "AWS_ACCESS_KEY_ID": "boto3's credential chain (the S3 store)",
    "AWS_SECRET_ACCESS_KEY": "boto3's credential chain (the S3 store)",
    "PYOPENGL_PLATFORM": "PyOpenGL (off-screen rendering)",
    "PROMETHEUS_MULTIPROC_DIR": "prometheus-client's multiprocess mode (the API's processes, api/http/metrics.py)",
}
# Of those, the ones that belong to one process kind (the rest must be the same for every FITE process).
PER_PROCESS_ENV = frozenset({"PROMETHEUS_MULTIPROC_DIR"})
SECRET_WORDS = ("PASSWORD", "SECRET")


# ------------------------------------------------------------------------------------------ settings


def setting_env_names(cls: type[Settings] = Settings) -> dict[str, str]:
    """Environment variable -> field name, from the class's fields, prefix and aliases."""
    prefix = str(cls.model_config.get("env_prefix", ""))
    names: dict[str, str] = {}
    for name, info in cls.model_fields.items():
        aliases: list[str] = []
        alias = info.validation_alias
        if isinstance(alias, AliasChoices):
            aliases = [c for c in alias.choices if isinstance(c, str)]
            aliases += [c.path[0] for c in alias.choices if isinstance(c, AliasPath) and isinstance(c.path[0], str)]
        elif isinstance(alias, str):
            aliases = [alias]
        if info.alias:
            aliases.append(info.alias)
        for env in aliases or [prefix + name]:
            names[env.upper()] = name
    return names


@contextmanager
def isolated_environ(env: Mapping[str, str]) -> Iterator[None]:
    with mock.patch.dict(os.environ, dict(env), clear=True):
        yield


def settings_from(env: Mapping[str, str]) -> Settings:
    """The settings a process with exactly ``env`` would read (SettingsError when invalid)."""
    with isolated_environ(env):
        return load_settings()


# ------------------------------------------------------------------------------------- interpolation

_VAR = re.compile(r"\$\$|\$\{([A-Za-z_][A-Za-z0-9_]*)(?:(:?[-?])([^}]*))?\}|\$([A-Za-z_][A-Za-z0-9_]*)")


class InterpolationError(ValueError):
    pass


def interpolate(value: str, env: Mapping[str, str]) -> str:
    """Compose's interpolation: ``$$``, ``$VAR``, ``${VAR}``, ``${VAR:-default}``, ``${VAR-default}``,
    ``${VAR:?message}``, ``${VAR?message}``."""

    def sub(m: re.Match[str]) -> str:
        if m.group(0) == "$$":
            return "$"
        name = m.group(1) or m.group(4)
        op, arg = m.group(2), m.group(3) or ""
        val = env.get(name, "")
        missing = (op in (":-", ":?") and not val) or (op in ("-", "?") and name not in env)
        if missing and op.endswith("?"):
            raise InterpolationError(f"{name}: {arg or 'required'}")
        return arg if missing else val

    return _VAR.sub(sub, value)


def _strings(obj: Any) -> Iterator[str]:
    if isinstance(obj, str):
        yield obj
    elif isinstance(obj, dict):
        for k, v in obj.items():
            yield from _strings(k)
            yield from _strings(v)
    elif isinstance(obj, list):
        for v in obj:
            yield from _strings(v)


def variables_used(obj: Any) -> dict[str, set[str]]:
    """Variable -> the operators it is used with ('' plain, ':-', ':?', ...) anywhere in ``obj``."""
    used: dict[str, set[str]] = {}
    for text in _strings(obj):
        for m in _VAR.finditer(text):
            if m.group(0) != "$$":
                used.setdefault(m.group(1) or m.group(4), set()).add(m.group(2) or "")
    return used


def interpolate_all(obj: Any, env: Mapping[str, str]) -> Any:
    if isinstance(obj, str):
        return interpolate(obj, env)
    if isinstance(obj, dict):
        return {k: interpolate_all(v, env) for k, v in obj.items()}
    if isinstance(obj, list):
        return [interpolate_all(v, env) for v in obj]
    return obj


def parse_env_file(text: str) -> dict[str, str]:
    env = {}
    for line in text.splitlines():
        line = line.strip()
        if line and not line.startswith("#") and "=" in line:
            key, _, value = line.partition("=")
            env[key.strip()] = value.strip().strip("'\"")
    return env


# ---------------------------------------------------------------------------------- service helpers


def service_env(service: Mapping[str, Any]) -> dict[str, str]:
    env = service.get("environment") or {}
    if isinstance(env, list):
        env = dict(item.split("=", 1) if "=" in item else (item, "") for item in env)
    return {str(k): "" if v is None else str(v) for k, v in env.items()}


def argv_of(command: Any) -> list[str]:
    if command is None:
        return []
    return list(map(str, command)) if isinstance(command, list) else shlex.split(str(command))


def healthcheck_text(service: Mapping[str, Any]) -> str:
    test = (service.get("healthcheck") or {}).get("test")
    return " ".join(map(str, test)) if isinstance(test, list) else str(test or "")


def named_mounts(service: Mapping[str, Any]) -> dict[str, str]:
    """Container path -> named volume, from the short (``name:/path``) and long syntaxes."""
    mounts = {}
    for item in service.get("volumes") or []:
        if isinstance(item, dict):
            if item.get("type", "volume") == "volume" and item.get("source"):
                mounts[str(item["target"])] = str(item["source"])
            continue
        src, _, rest = str(item).partition(":")
        if rest and not src.startswith((".", "/", "~", "$")):
            mounts[rest.split(":")[0]] = src
    return mounts


def tmpfs_mounts(service: Mapping[str, Any]) -> set[str]:
    """Container paths of the service's tmpfs mounts (empty at every start of the container)."""
    short = service.get("tmpfs") or []
    paths = {str(p).split(":")[0] for p in ([short] if isinstance(short, str) else short)}
    long = service.get("volumes") or []
    return paths | {str(v["target"]) for v in long if isinstance(v, dict) and v.get("type") == "tmpfs"}


def is_one_shot(service: Mapping[str, Any]) -> bool:
    return str(service.get("restart", "no")) == "no"


def fite_services(services: Mapping[str, Any]) -> list[str]:
    """The services that run the FITE image (built from the Dockerfile)."""
    image = (services.get("api") or {}).get("image")
    return [n for n, s in services.items() if s.get("build") is not None or (image and s.get("image") == image)]


def check_python_snippet(code: str, where: str) -> list[str]:
    """A ``python -c`` program: it compiles, its ``from X import Y`` resolve, and every attribute it
    reads from ``get_settings()`` is a field or property of Settings."""
    try:
        tree = ast.parse(code)
    except SyntaxError as err:
        return [f"{where}: the python -c program does not compile: {err}"]
    problems = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module:
            try:
                module = importlib.import_module(node.module)
            except ImportError as err:
                problems.append(f"{where}: {err}")
                continue
            problems += [f"{where}: {node.module} has no {a.name!r}" for a in node.names if not hasattr(module, a.name)]
    bound = {
        t.id
        for node in ast.walk(tree)
        if isinstance(node, ast.Assign)
        and isinstance(node.value, ast.Call)
        and getattr(node.value.func, "id", None) == "get_settings"
        for t in node.targets
        if isinstance(t, ast.Name)
    }
    for node in ast.walk(tree):
        if not isinstance(node, ast.Attribute):
            continue
        base = node.value
        of_settings = (isinstance(base, ast.Name) and base.id in bound) or (
            isinstance(base, ast.Call) and getattr(base.func, "id", None) == "get_settings"
        )
        if of_settings and not hasattr(Settings, node.attr) and node.attr not in Settings.model_fields:
            problems.append(f"{where}: Settings has no {node.attr!r}")
    return problems


# ------------------------------------------------------------------------------------------- checks


def check_compose(doc: Any, env_file: Mapping[str, str], dockerfile_text: str | None = None) -> list[str]:
    """docker-compose.yml's problems (empty: fine); ``env_file``: the variables of .env.example."""
    if not isinstance(doc, dict) or not isinstance(doc.get("services"), dict):
        return ["docker-compose.yml has no services"]
    raw: dict[str, Any] = doc["services"]
    problems = [f"no service {name!r} ({what})" for name, what in SERVICES.items() if name not in raw]
    if problems:
        return problems
    problems += _check_variables(doc, env_file)
    try:
        services = interpolate_all(raw, env_file)
    except InterpolationError as err:
        return [*problems, f"interpolation with .env.example fails: {err}"]
    fite = fite_services(services)
    problems += [
        f"{n} does not run the FITE image (build: . from the Dockerfile)" for n in FITE_PROCESSES if n not in fite
    ]
    problems += _check_images(services)
    problems += _check_health_and_order(services, fite)
    problems += _check_volumes(doc, services)
    problems += _check_environment(raw, services, fite)
    problems += _check_commands(services, fite, dockerfile_text)
    return problems


def _check_variables(doc: dict[str, Any], env_file: Mapping[str, str]) -> list[str]:
    """Every variable is in .env.example; secrets are required (``:?``), never defaulted, and
    .env.example holds placeholders for them."""
    used = variables_used(doc)
    problems = [f".env.example's {var} is used nowhere in the compose file" for var in env_file if var not in used]
    for var, ops in used.items():
        if var not in env_file and not ops & {":-", "-"}:
            problems.append(f"${{{var}}} is used but not in .env.example (and has no default)")
        if any(w in var for w in SECRET_WORDS):
            if ops - {":?", "?"}:
                problems.append(f"${{{var}}} is a secret: use ${{{var}:?...}} (required, no default)")
            if not env_file.get(var, "").startswith("change-me"):
                problems.append(f".env.example's {var} must be a change-me placeholder, not a secret")
    return problems


def _check_images(services: Mapping[str, Any]) -> list[str]:
    problems = []
    for name, svc in services.items():
        if svc.get("image") and (problem := image_tag_problem(str(svc["image"]))):
            problems.append(f"{name}: {problem}")
        if not svc.get("image") and not svc.get("build"):
            problems.append(f"{name}: neither image nor build")
    return problems


def _check_health_and_order(services: Mapping[str, Any], fite: list[str]) -> list[str]:
    problems = []
    one_shots = [n for n in services if is_one_shot(services[n])]
    for name in (n for n in services if n not in one_shots):
        hc = services[name].get("healthcheck") or {}
        if not hc.get("test") or hc.get("disable") or argv_of(hc.get("test"))[:1] == ["NONE"]:
            problems.append(f"{name}: no healthcheck")
    if "/healthz" not in healthcheck_text(services["api"]):
        problems.append("api: its healthcheck must probe /healthz")
    for name in WORKERS:
        if services[name].get("stop_signal") != "SIGQUIT":
            problems.append(f"{name}: must stop cold (stop_signal: SIGQUIT), as api.serve.stop stops workers")
        if not services[name].get("healthcheck"):
            problems.append(f"{name}: would inherit the image's HTTP healthcheck; give it its own")
        elif "/healthz" in healthcheck_text(services[name]):
            problems.append(f"{name}: a worker serves no HTTP; its healthcheck cannot probe /healthz")
    for name, svc in services.items():
        deps = svc.get("depends_on") or {}
        if isinstance(deps, list):
            problems.append(f"{name}: depends_on without conditions (use condition: service_healthy)")
            deps = {d: {} for d in deps}
        for dep, spec in deps.items():
            cond = (spec or {}).get("condition")
            if dep not in services:
                problems.append(f"{name}: depends on unknown service {dep!r}")
            elif dep in one_shots and cond != "service_completed_successfully":
                problems.append(f"{name}: one-shot {dep} needs condition: service_completed_successfully")
            elif dep not in one_shots and cond != "service_healthy":
                problems.append(f"{name}: {dep} needs condition: service_healthy (has {cond})")
    for name in FITE_PROCESSES:
        deps = services[name].get("depends_on") or {}
        for dep in (*BACKING, *(o for o in one_shots if o in fite)):
            if dep not in deps:
                problems.append(f"{name}: does not wait for {dep}")
    return problems


def _check_volumes(doc: Mapping[str, Any], services: Mapping[str, Any]) -> list[str]:
    """Named volumes declared and used; the state of Redis, PostgreSQL and the store on them; Redis's
    append-only file on; PostgreSQL probed with pg_isready."""
    problems = []
    declared = set((doc.get("volumes") or {}).keys())
    used: set[str] = set()
    for name, svc in services.items():
        mounts = named_mounts(svc)
        used |= set(mounts.values())
        problems += [
            f"{name}: volume {v!r} is not declared under volumes:" for v in mounts.values() if v not in declared
        ]
        data_dir = service_env(svc).get("FITE_DATA_DIR")
        if name in FITE_PROCESSES and data_dir and data_dir not in mounts:
            problems.append(f"{name}: FITE_DATA_DIR={data_dir} is not on a named volume")
    for name, path in STATEFUL_MOUNTS.items():
        if path not in named_mounts(services[name]):
            problems.append(f"{name}: no named volume at {path} (its data would go with the container)")
    problems += [f"volume {v!r} is declared but no service mounts it" for v in sorted(declared - used)]
    redis_cmd = argv_of(services["redis"].get("command"))
    if flag_value(redis_cmd, "--appendonly") != "yes":
        problems.append("redis: no --appendonly yes (jobs in the queue would be lost at a restart)")
    if "pg_isready" not in healthcheck_text(services["postgres"]):
        problems.append("postgres: its healthcheck must run pg_isready")
    return problems


def _check_environment(raw: Mapping[str, Any], services: Mapping[str, Any], fite: list[str]) -> list[str]:
    """Every variable a setting (or a known library's); the same environment for every FITE process;
    every deployment setting set; the values valid and in agreement with the other services."""
    problems = []
    known = setting_env_names()
    envs = {n: service_env(raw[n]) for n in fite}
    for name, env in envs.items():
        for var in env:
            if var.upper() not in known and var not in THIRD_PARTY_ENV:
                problems.append(f"{name}: {var} is not a setting of api.core.settings.Settings (nor a known library's)")
        shared, api_shared = _shared(env), _shared(envs["api"])
        if shared != api_shared:
            diff = sorted(set(shared.items()) ^ set(api_shared.items()))
            problems.append(f"{name}: its environment differs from the API's: {diff}")
    for field_name in DEPLOYMENT_SETTINGS:
        if field_name not in Settings.model_fields:
            problems.append(f"Settings has no field {field_name!r} any more (update the deployment)")
            continue
        names = {e for e, f in known.items() if f == field_name}
        for name in FITE_PROCESSES:
            if not names & {v.upper() for v in envs.get(name, {})}:
                problems.append(f"{name}: does not set {field_name} ({' or '.join(sorted(names))})")
    return problems + _check_values(services)


def _shared(env: Mapping[str, str]) -> dict[str, str]:
    return {k: v for k, v in env.items() if k not in PER_PROCESS_ENV}


def _check_values(services: Mapping[str, Any]) -> list[str]:
    """The values, read by the settings class as the processes would, against the other services."""
    try:
        settings = settings_from(service_env(services["api"]))
    except SettingsError as err:
        return [f"api: its environment is not a valid configuration: {err}"]
    problems = []
    if settings.store != "s3":
        problems.append(f"the store is {settings.store!r}: machines share artefacts only through s3")
    if settings.auth_mode != "keys":
        problems.append(f"auth mode {settings.auth_mode!r}: a deployment on a network needs API keys")
    limits = settings.time_limits()
    if limits and settings.redelivery_after_s <= max(limits.values()):
        longest = max(limits, key=limits.__getitem__)
        problems.append(
            f"FITE_VISIBILITY_TIMEOUT_S={settings.redelivery_after_s:g} does not exceed {longest} "
            f"({limits[longest]:g} s): Redis would hand a running task to a second worker"
        )
    redis = urlsplit(settings.require_redis())
    if (redis.hostname, redis.port or 6379) != ("redis", 6379):
        problems.append(f"REDIS_URL points at {redis.hostname}:{redis.port}, not the redis service")
    password = flag_value(argv_of(services["redis"].get("command")), "--requirepass")
    if password is not None and redis.password != password:
        problems.append("REDIS_URL's password is not redis's --requirepass")
    pg = service_env(services["postgres"])
    db = urlsplit(settings.sqlalchemy_url)
    want = ("postgres", pg.get("POSTGRES_USER", "postgres"), pg.get("POSTGRES_PASSWORD"))
    want_db = pg.get("POSTGRES_DB", want[1])
    if not settings.sqlalchemy_url.startswith("postgresql"):
        problems.append(f"the database is {settings.sqlalchemy_url.split(':')[0]}, not PostgreSQL")
    elif (db.hostname, db.username, db.password) != want or db.path.lstrip("/") != want_db:
        problems.append("DATABASE_URL's host, user, password or database is not the postgres service's")
    s3_env, api_env = service_env(services["s3"]), service_env(services["api"])
    endpoint = urlsplit(settings.s3_endpoint_url or "")
    if endpoint.hostname != "s3" or f":{endpoint.port}/" not in healthcheck_text(services["s3"]):
        problems.append(f"FITE_S3_ENDPOINT_URL {settings.s3_endpoint_url} is not the s3 service's probed port")
    for var in ("AWS_ACCESS_KEY_ID", "AWS_SECRET_ACCESS_KEY"):
        if api_env.get(var) != s3_env.get(var):
            problems.append(f"{var} of the FITE processes is not the s3 service's")
    if s3_env.get("S3_BUCKET") not in (None, settings.s3_bucket):
        problems.append(f"the s3 service creates bucket {s3_env['S3_BUCKET']}; the settings use {settings.s3_bucket}")
    return problems


def _check_commands(services: Mapping[str, Any], fite: list[str], dockerfile_text: str | None) -> list[str]:
    """Workers: api.serve.worker_args on every queue of api.core.queue; the API: api.serve.api_args, the
    Dockerfile's CMD, its port published; the one-shot programs resolve."""
    problems, queues = [], set()
    for name in WORKERS:
        argv = argv_of(services[name].get("command"))
        queue, node = flag_value(argv, "-Q"), flag_value(argv, "-n")
        if queue not in QUEUES:
            problems.append(f"{name}: queue {queue!r} is not one of api.core.queue.QUEUES {QUEUES}")
            continue
        queues.add(queue)
        if argv != (expected := ["python", *worker_args(queue, str(node))]):
            problems.append(f"{name}: command {argv} is not api.serve.worker_args: {expected}")
        if not node or "%h" not in node:
            problems.append(f"{name}: the node name {node!r} must contain %h (unique per container)")
        problems += check_import_target(str(flag_value(argv, "-A")), name)
    if queues != set(QUEUES):
        problems.append(f"the workers serve {sorted(queues)}, not every queue of {QUEUES}")
    image_cmd = dockerfile_cmd(dockerfile_text) if dockerfile_text else None
    api_cmd = argv_of(services["api"].get("command")) or image_cmd or []
    problems += check_api_command(api_cmd, "api")
    if image_cmd is not None and api_cmd != image_cmd:
        problems.append("api: its command differs from the Dockerfile's CMD")
    workers = flag_value(api_cmd, "--workers")
    mp_dir = service_env(services["api"]).get("PROMETHEUS_MULTIPROC_DIR")
    if workers and workers.isdigit() and int(workers) > 1:
        if not mp_dir:
            problems.append(f"api: {workers} processes without PROMETHEUS_MULTIPROC_DIR: /metrics shows one of them")
        elif mp_dir not in tmpfs_mounts(services["api"]):
            problems.append(f"api: PROMETHEUS_MULTIPROC_DIR={mp_dir} is not a tmpfs (it must be empty at each start)")
    port = flag_value(api_cmd, "--port")
    if not any(str(p).split(":")[-1] == port for p in services["api"].get("ports") or []):
        problems.append(f"api: its port {port} is not published")
    for name in (n for n in fite if is_one_shot(services[n])):
        argv = argv_of(services[name].get("command"))
        if argv[:2] == ["python", "-c"]:
            problems += check_python_snippet(argv[2], name)
    return problems


def load_compose(path: Path = ROOT / "docker-compose.yml") -> Any:
    return yaml.safe_load(path.read_text())
