"""A Python client of the service (httpx): what ``make demo``, the end-to-end tests and users' scripts use.

Example::

    with FiteClient("http://127.0.0.1:8000", api_key=os.environ.get("FITE_API_KEY")) as c:
        subject = c.create_subject("alice")
        outfit = c.create_outfit(subject["id"], "skirt")
        for path in sorted(Path("data/skirt/train").glob("*.npz")):
            c.upload_scan(outfit["id"], path)
        job = c.wait(c.start_template(outfit["id"], preset="cpu")["id"], on_progress=print)
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import httpx

JobDict = dict[str, Any]
TERMINAL = ("succeeded", "failed", "cancelled")


class FiteError(Exception):
    """An error answer of the service (its problem+json body in ``problem``)."""

    def __init__(self, status: int, problem: dict[str, Any]) -> None:
        self.status = status
        self.problem = problem
        detail = problem.get("detail", "")
        accepted = problem.get("accepted")
        super().__init__(f"HTTP {status}: {detail}" + (f" (accepted: {accepted})" if accepted else ""))


class JobFailed(Exception):
    def __init__(self, job: JobDict) -> None:
        self.job = job
        err = job.get("error") or {}
        super().__init__(f"job {job['id']} {job['state']}: {err.get('what', '')} {err.get('why', '')}".strip())


class FiteClient:
    """The service's API over HTTP. ``api_key``: a tenant's key (``fite keys create --tenant T``), sent as
    ``Authorization: Bearer <key>`` on every request; none for a server in open mode (``fite serve``)."""

    def __init__(
        self,
        base_url: str,
        timeout: float = 60.0,
        transport: httpx.BaseTransport | None = None,
        api_key: str | None = None,
    ) -> None:
        headers = {"Authorization": f"Bearer {api_key}"} if api_key else {}
        self.http = httpx.Client(base_url=base_url, timeout=timeout, transport=transport, headers=headers)

    def __enter__(self) -> FiteClient:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def close(self) -> None:
        self.http.close()

    # ------------------------------------------------------------------ plumbing
    def _check(self, r: httpx.Response) -> httpx.Response:
        if r.status_code >= 400:
            try:
                problem = r.json()
            except ValueError:
                problem = {"detail": r.text[:500]}
            raise FiteError(r.status_code, problem)
        return r

    def _json(self, method: str, url: str, **kw: Any) -> Any:
        return self._check(self.http.request(method, url, **kw)).json()

    @staticmethod
    def _job_body(webhook_url: str | None, **fields: Any) -> dict[str, Any]:
        body = {k: v for k, v in fields.items() if v is not None}
        if webhook_url:
            body["webhook_url"] = webhook_url
        return body

    @staticmethod
    def _headers(idempotency_key: str | None) -> dict[str, str]:
        return {"Idempotency-Key": idempotency_key} if idempotency_key else {}

    # ------------------------------------------------------------------ resources
    def ready(self) -> dict[str, Any]:
        return self.http.get("/readyz").json()

    def create_subject(self, name: str, body: str = "default", betas: list[float] | None = None) -> dict[str, Any]:
        return self._json("POST", "/v1/subjects", json={"name": name, "body": body, "betas": betas})

    def create_outfit(self, subject_id: str, name: str) -> dict[str, Any]:
        return self._json("POST", f"/v1/subjects/{subject_id}/outfits", json={"name": name})

    def upload_scan(self, outfit_id: str, path: str | Path, split: str = "train") -> list[dict[str, Any]]:
        """A FITE scan .npz, or a .zip of them; returns the stored scans."""
        path = Path(path)
        with path.open("rb") as f:
            files = {"file": (path.name, f, "application/octet-stream")}
            return self._json("POST", f"/v1/outfits/{outfit_id}/scans", files=files, data={"split": split})["scans"]

    def upload_mesh_scan(
        self, outfit_id: str, mesh: str | Path, fit: str | Path, split: str = "train"
    ) -> list[dict[str, Any]]:
        mesh, fit = Path(mesh), Path(fit)
        with mesh.open("rb") as fm, fit.open("rb") as ff:
            files = {"mesh": (mesh.name, fm), "fit": (fit.name, ff)}
            return self._json("POST", f"/v1/outfits/{outfit_id}/scans", files=files, data={"split": split})["scans"]

    def upload_bare_scan(
        self, outfit_id: str, mesh: str | Path, units: str = "m", up: str = "y", split: str = "train"
    ) -> list[dict[str, Any]]:
        """A scan without a fit: a closed .ply/.obj mesh, or a .ply of points with normals (no faces), in
        ``units`` (m, cm, mm) with ``up`` (y, z) as its up axis; stored with ``fit: "none"`` until a
        registration job (:meth:`start_registration`) fits it."""
        mesh = Path(mesh)
        with mesh.open("rb") as fm:
            files = {"mesh": (mesh.name, fm)}
            data = {"split": split, "units": units, "up": up}
            return self._json("POST", f"/v1/outfits/{outfit_id}/scans", files=files, data=data)["scans"]

    def scans(self, outfit_id: str, split: str | None = None) -> list[dict[str, Any]]:
        """The outfit's scans (every page), each with its ``fit`` status and, once registered, ``residuals``."""
        out: list[dict[str, Any]] = []
        params: dict[str, Any] = {"limit": 100, "offset": 0} | ({"split": split} if split else {})
        while True:
            page = self._json("GET", f"/v1/outfits/{outfit_id}/scans", params=params)
            out += page["items"]
            params["offset"] += len(page["items"])
            if not page["items"] or params["offset"] >= page["total"]:
                return out

    def start_registration(
        self,
        subject_id: str,
        preset: str = "default",
        steps: int | None = None,
        calibration: str | None = None,
        webhook_url: str | None = None,
        idempotency_key: str | None = None,
    ) -> JobDict:
        """Fit the subject's scans uploaded without fits (and, once, its shape)."""
        body = self._job_body(webhook_url, preset=preset, steps=steps, calibration=calibration)
        return self._json(
            "POST", f"/v1/subjects/{subject_id}/registration-jobs", json=body, headers=self._headers(idempotency_key)
        )

    def start_template(
        self,
        outfit_id: str,
        preset: str = "cpu",
        steps: int | None = None,
        webhook_url: str | None = None,
        idempotency_key: str | None = None,
    ) -> JobDict:
        body = self._job_body(webhook_url, preset=preset, steps=steps)
        return self._json(
            "POST", f"/v1/outfits/{outfit_id}/template-jobs", json=body, headers=self._headers(idempotency_key)
        )

    def start_avatar(
        self,
        subject_id: str,
        outfit_ids: list[str],
        name: str = "avatar",
        preset: str = "cpu",
        steps: int | None = None,
        baseline: str | None = None,
        webhook_url: str | None = None,
        idempotency_key: str | None = None,
    ) -> JobDict:
        body = self._job_body(
            webhook_url,
            subject_id=subject_id,
            outfit_ids=outfit_ids,
            name=name,
            preset=preset,
            steps=steps,
            baseline=baseline,
        )
        return self._json("POST", "/v1/avatars", json=body, headers=self._headers(idempotency_key))

    def start_fit_scan(
        self, avatar_id: str, scan_id: str, outfit: str, name: str | None = None, steps: int | None = None
    ) -> JobDict:
        body = self._job_body(None, scan_id=scan_id, outfit=outfit, name=name, steps=steps)
        return self._json("POST", f"/v1/avatars/{avatar_id}/fit-scan-jobs", json=body)

    def start_animation(
        self,
        avatar_id: str,
        outfit: str,
        poses: str | Path = "dance",
        method: str = "fite",
        webhook_url: str | None = None,
    ) -> JobDict:
        """``poses``: a built-in motion's name (``dance``) or a pose-sequence file to upload."""
        if str(poses) == "dance" and not Path(poses).exists():
            body = self._job_body(webhook_url, outfit=outfit, motion="dance", method=method)
            return self._json("POST", f"/v1/avatars/{avatar_id}/animations", json=body)
        path = Path(poses)
        data = {"outfit": outfit, "method": method, **({"webhook_url": webhook_url} if webhook_url else {})}
        with path.open("rb") as f:
            return self._json(
                "POST", f"/v1/avatars/{avatar_id}/animations/upload", files={"poses": (path.name, f)}, data=data
            )

    def job(self, job_id: str) -> JobDict:
        return self._json("GET", f"/v1/jobs/{job_id}")

    def cancel(self, job_id: str) -> JobDict:
        return self._json("POST", f"/v1/jobs/{job_id}/cancel")

    def wait(
        self,
        job_id: str,
        on_progress: Callable[[JobDict], None] | None = None,
        poll_s: float = 1.0,
        timeout_s: float | None = None,
        raise_on_failure: bool = True,
    ) -> JobDict:
        """Poll until the job ends; ``on_progress`` sees every poll. Raises :class:`JobFailed` unless it succeeded."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while True:
            job = self.job(job_id)
            if on_progress is not None:
                on_progress(job)
            if job["state"] in TERMINAL:
                if job["state"] != "succeeded" and raise_on_failure:
                    raise JobFailed(job)
                return job
            if deadline is not None and time.monotonic() > deadline:
                raise TimeoutError(f"job {job_id} still {job['state']} after {timeout_s} s")
            time.sleep(poll_s)

    def avatar(self, avatar_id: str) -> dict[str, Any]:
        return self._json("GET", f"/v1/avatars/{avatar_id}")

    def animation(self, animation_id: str) -> dict[str, Any]:
        return self._json("GET", f"/v1/animations/{animation_id}")

    def frame(self, animation_id: str, k: int, format: str = "ply", encoding: str = "float32") -> bytes:
        params = {"format": format, "encoding": encoding}
        return self._check(self.http.get(f"/v1/animations/{animation_id}/frames/{k}", params=params)).content

    def download_frames(self, animation_id: str, out_dir: str | Path) -> list[Path]:
        """Every frame as ``frame_XXXX.ply`` in ``out_dir``."""
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        count = self.animation(animation_id)["frames"] or 0
        paths = []
        for k in range(count):
            path = out / f"frame_{k:04d}.ply"
            path.write_bytes(self.frame(animation_id, k))
            paths.append(path)
        return paths

    def _download(self, url: str, path: str | Path) -> Path:
        """Stream ``url`` into ``path`` (the body is never held whole in memory)."""
        path = Path(path)
        with self.http.stream("GET", url) as r:
            if r.status_code >= 400:
                r.read()
                self._check(r)
            with path.open("wb") as f:
                for chunk in r.iter_bytes():
                    f.write(chunk)
        return path

    def download_archive(self, animation_id: str, path: str | Path) -> Path:
        return self._download(f"/v1/animations/{animation_id}/archive", path)

    def start_export(
        self, animation_id: str, format: str = "glb", normals: bool = True, webhook_url: str | None = None
    ) -> JobDict:
        """An export job of a computed animation: ``glb``, ``ply_mesh`` or ``poisson_ply``."""
        body = self._job_body(webhook_url, format=format, normals=normals)
        return self._json("POST", f"/v1/animations/{animation_id}/exports", json=body)

    def exports(self, animation_id: str) -> list[dict[str, Any]]:
        return self._json("GET", f"/v1/animations/{animation_id}/exports")

    def download_export(self, animation_id: str, format: str, path: str | Path) -> Path:
        """The newest ``format`` export of the animation (.glb, or a zip of PLY meshes)."""
        return self._download(f"/v1/animations/{animation_id}/exports/{format}", path)

    def preview(self, kind: str, ident: str) -> bytes:
        """The PNG preview of an avatar (``kind="avatar"``) or an animation (``kind="animation"``)."""
        if kind not in ("avatar", "animation"):
            raise ValueError(f"preview kind {kind!r}; accepted: avatar | animation")
        return self._check(self.http.get(f"/v1/{kind}s/{ident}/preview.png")).content

    def pose(
        self,
        avatar_id: str,
        outfit: str,
        poses: list[list[float]],
        transl: list[list[float]] | None = None,
        encoding: str = "float32",
    ) -> bytes:
        body = {"outfit": outfit, "poses": poses, "transl": transl, "encoding": encoding}
        return self._check(self.http.post(f"/v1/avatars/{avatar_id}/pose", json=body)).content

    def artefacts(self, owner_id: str | None = None) -> list[dict[str, Any]]:
        params = {"owner_id": owner_id} if owner_id else {}
        return self._json("GET", "/v1/artefacts", params=params)["items"]

    def download_artefact(self, artefact_id: str, path: str | Path) -> Path:
        return self._download(f"/v1/artefacts/{artefact_id}/content", path)
