"""schemathesis against openapi/openapi.json on a live service: every operation, positive and negative
cases (the examples, coverage and fuzzing phases), deterministic (``generation.deterministic``: the
same cases on every run), with the checks that no answer is a 5xx and that every answer conforms to
the description (a documented status code, its content type, its schema).

The service is real (uvicorn on loopback, PostgreSQL, Redis) and holds resources of every kind,
made through the API before the run (a subject, an outfit and its scans, a trained baseline avatar
and its animation, jobs, artefacts): path ids come from those most of the time (schemathesis
dictionaries), so the cases reach the routes' own logic rather than 404s. The training worker is
stopped before the run, so the training jobs schemathesis creates stay queued; the animation worker
runs under a one-second job time limit, so it sheds the animation jobs; a pose worker answers posing requests.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import httpx
import pytest

from tests.e2e.stack import ROOT
from tests.hardening.live import LIVE_GROUP, Live

pytestmark = [pytest.mark.slow, LIVE_GROUP]

OPENAPI = ROOT / "openapi" / "openapi.json"
MAX_EXAMPLES = 25  # per operation and phase
CHECKS = ("not_a_server_error", "status_code_conformance", "content_type_conformance", "response_schema_conformance")
ID_PARAMS = {
    "subject_id": "subject",
    "outfit_id": "outfit",
    "scan_id": "scan",
    "avatar_id": "avatar",
    "job_id": "job",
    "animation_id": "animation",
    "artefact_id": "artefact",
}


def config_toml(live: Live, report: Path) -> str:
    """The run's configuration: deterministic generation, the checks, dictionaries of real ids."""
    lines = [
        f'base-url = "{live.url}"',
        "workers = 1",
        "continue-on-failure = true",
        "request-timeout = 60",
        "[generation]",
        "deterministic = true",
        f"max-examples = {MAX_EXAMPLES}",
        'database = "none"',
        'mode = "all"',
        "[phases.stateful]",
        "enabled = false",
        "[checks]",
        "enabled = false",
        *(f"{check}.enabled = true" for check in CHECKS),
        "[reports.ndjson]",
        "enabled = true",
        f'path = "{report}"',
        "[headers]",
        *(f'"{k}" = "{v}"' for k, v in live.headers.items()),
        "[parameters]",
        *(
            f'"path.{param}" = {{ dictionary = "{kind}", probability = 0.8 }}'
            for param, kind in ID_PARAMS.items()
            if kind in live.ids
        ),
        "[dictionaries]",
        *(f"{kind} = {{ values = {json.dumps(ids)} }}" for kind, ids in sorted(live.ids.items())),
        # the DELETE operations delete resources of their own, so that the rest stay for every operation
        "[[operations]]",
        'include-method = "DELETE"',
        "phases.coverage.extra-data-sources.responses = false",  # not the ids other answers hold
        "phases.fuzzing.extra-data-sources.responses = false",
        "[operations.parameters]",
        *(
            f'"path.{param}" = {{ dictionary = "doomed_{kind}", probability = 0.8 }}'
            for param, kind in ID_PARAMS.items()
            if f"doomed_{kind}" in live.ids
        ),
        # a job's event stream ends when the job has: streams of finished jobs (or of unknown ids)
        "[[operations]]",
        'include-operation-id = "jobEvents"',
        "[operations.parameters]",
        '"path.job_id" = { dictionary = "finished_job", probability = 0.9 }',
    ]
    return "\n".join(lines) + "\n"


def read_report(report: Path) -> tuple[dict[str, int], list[dict]]:
    """Cases run per operation and the failures, from the ndjson event log."""
    cases: dict[str, int] = {}
    failures: list[dict] = []
    for line in report.read_text().splitlines():
        event = json.loads(line)
        for name, body in event.items():
            if name == "ScenarioFinished":
                label = body.get("recorder", {}).get("label") or body.get("label")
                n = len(body.get("recorder", {}).get("cases", {}))
                if label:
                    cases[label] = cases.get(label, 0) + n
                for check_list in body.get("recorder", {}).get("checks", {}).values():
                    failures += [c for c in check_list if c.get("status") == "FAILURE"]
    return cases, failures


def test_schemathesis_finds_no_server_error_and_no_answer_outside_the_description(trained_live: Live, tmp_path: Path):
    live = trained_live
    report = tmp_path / "events.ndjson"
    config = tmp_path / "schemathesis.toml"
    config.write_text(config_toml(live, report))
    cmd = [sys.executable, "-m", "schemathesis.cli", "--config-file", str(config), "run", str(OPENAPI)]
    cmd += ["--no-color", "--phases", "examples,coverage,fuzzing"]
    proc = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=900)
    out = proc.stdout + proc.stderr
    (tmp_path / "schemathesis.txt").write_text(out)
    summary = out[out.rfind("SUMMARY") :] if "SUMMARY" in out else out[-3000:]
    assert proc.returncode == 0, out[-20000:] + "\n\n" + live.stack.tail("api", 80)
    paths = json.loads(OPENAPI.read_text())["paths"]
    operations = {f"{m.upper()} {p}" for p, ops in paths.items() for m in ops if m != "parameters"}
    tested = re.search(r"Tested: (\d+)", summary)
    assert tested and int(tested.group(1)) == len(operations), summary
    generated = re.search(r"(\d+) generated", summary)
    assert generated and int(generated.group(1)) >= 20 * len(operations), summary
    cases, _ = read_report(report)
    uploads = [op for op in cases if op.startswith("POST") and ("/scans" in op or "/upload" in op)]
    assert uploads and all(cases[op] > 0 for op in uploads), cases
    (tmp_path / "summary.txt").write_text(summary)
    # afterwards the service is healthy and answers a normal request
    with live.client() as c:
        assert c.get("/healthz").status_code == 200
        subject = c.post("/v1/subjects", json={"name": "after", "body": "default"})
        assert subject.status_code == 201, subject.text
        assert c.get(f"/v1/subjects/{subject.json()['id']}").status_code == 200
        assert c.get(f"/v1/avatars/{live.ids['avatar'][0]}").status_code == 200  # never deleted
    assert httpx.get(live.url + "/readyz", timeout=10).status_code == 200
