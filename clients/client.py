"""A Python client of the Shepherd REST service (``shepherd serve``).

    with ShepherdClient() as shepherd:          # the local service, its token file
        job = shepherd.submit({"task": "FetchPush-v4", "steps": 200_000})
        print(shepherd.job(job["id"])["progress"])

Every method returns the service's JSON; an error answer raises ``ServiceError`` with
the service's detail, which names the field at fault.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx

from service.settings import DEFAULT_URL, read_token


class ServiceError(Exception):
    """The service refused a request, or could not be reached."""

    def __init__(self, message: str, status: int | None = None) -> None:
        super().__init__(message)
        self.status = status


class ShepherdClient:
    def __init__(
        self,
        url: str = DEFAULT_URL,
        token: str | None = None,
        token_file: Path | None = None,
        timeout_s: float = 30.0,
    ) -> None:
        """``token`` defaults to ``$SHEPHERD_TOKEN``, else the token file (by default the
        one ``shepherd serve`` writes in its data directory)."""
        self.url = url.rstrip("/")
        token = token if token is not None else read_token(token_file)
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        self._http = httpx.Client(base_url=self.url, headers=headers, timeout=timeout_s)

    def __enter__(self) -> ShepherdClient:
        return self

    def __exit__(self, *_: object) -> None:
        self.close()

    def close(self) -> None:
        self._http.close()

    def _request(self, method: str, path: str, **kwargs: Any) -> httpx.Response:
        try:
            response = self._http.request(method, path, **kwargs)
        except httpx.TransportError as exc:
            raise ServiceError(
                f"cannot reach the service at {self.url} ({exc}); start it with 'shepherd serve'"
            ) from None
        if response.status_code >= 400:
            try:
                detail = response.json().get("detail", response.text)
            except (json.JSONDecodeError, AttributeError):
                detail = response.text
            raise ServiceError(f"{detail} (HTTP {response.status_code})", response.status_code)
        return response

    def submit(
        self,
        spec: dict[str, Any],
        idempotency_key: str | None = None,
        workers: int | None = None,
    ) -> dict[str, Any]:
        """``workers``: the job's local simulator worker processes (default: the service's)."""
        headers = {"Idempotency-Key": idempotency_key} if idempotency_key else {}
        body = spec if workers is None else {**spec, "workers": workers}
        return dict(self._request("POST", "/jobs", json=body, headers=headers).json())

    def jobs(self, status: str | None = None, limit: int = 50, offset: int = 0) -> dict[str, Any]:
        params: dict[str, Any] = {"limit": limit, "offset": offset}
        if status:
            params["status"] = status
        return dict(self._request("GET", "/jobs", params=params).json())

    def job(self, job_id: str) -> dict[str, Any]:
        return dict(self._request("GET", f"/jobs/{job_id}").json())

    def metrics(
        self, job_id: str, kind: str | None = None, after_step: int = 0
    ) -> list[dict[str, Any]]:
        """Every row so far (with ``env_steps > after_step``), page by page."""
        rows: list[dict[str, Any]] = []
        cursor: int | None = after_step
        while cursor is not None:
            params: dict[str, Any] = {"after_step": cursor}
            if kind:
                params["kind"] = kind
            page = self._request("GET", f"/jobs/{job_id}/metrics", params=params).json()
            rows.extend(page["rows"])
            cursor = page["next_after_step"]
        return rows

    def events(
        self, job_id: str, last_event_id: int | None = None
    ) -> Iterator[tuple[str, str | None, dict[str, Any]]]:
        """(event, id, data) of the job's event stream, until its ``end`` event."""
        headers = {"Last-Event-ID": str(last_event_id)} if last_event_id else {}
        try:
            with self._http.stream(
                "GET", f"/jobs/{job_id}/events", headers=headers, timeout=None
            ) as response:
                if response.status_code >= 400:
                    response.read()
                    raise ServiceError(
                        f"{response.json().get('detail')} (HTTP {response.status_code})",
                        response.status_code,
                    )
                event, event_id, data = "message", None, ""
                for line in response.iter_lines():
                    if line.startswith(":"):
                        continue
                    if line == "":
                        if data:
                            yield event, event_id, json.loads(data)
                            if event == "end":
                                return
                        event, event_id, data = "message", None, ""
                        continue
                    name, _, value = line.partition(":")
                    value = value.removeprefix(" ")
                    if name == "event":
                        event = value
                    elif name == "id":
                        event_id = value
                    elif name == "data":
                        data += value
        except httpx.TransportError as exc:
            raise ServiceError(f"event stream from {self.url} broke: {exc}") from None

    def plot(self, job_id: str) -> bytes:
        return self._request("GET", f"/jobs/{job_id}/plot.png").content

    def stop(self, job_id: str) -> dict[str, Any]:
        return dict(self._request("POST", f"/jobs/{job_id}/stop").json())

    def resume(self, job_id: str) -> dict[str, Any]:
        """Queue a stopped or failed job again; it continues from its last checkpoint."""
        return dict(self._request("POST", f"/jobs/{job_id}/resume").json())

    def delete(self, job_id: str) -> None:
        self._request("DELETE", f"/jobs/{job_id}")

    def worker_token(self, job_id: str) -> dict[str, Any]:
        """The job's token for ``shepherd worker --token-file`` (``shepherd_job``, ``secret``)
        and the endpoints the service takes workers on (``connect``)."""
        return dict(self._request("GET", f"/jobs/{job_id}/worker-token").json())

    def workers(self) -> dict[str, Any]:
        return dict(self._request("GET", "/workers").json())

    def health(self) -> dict[str, Any]:
        return dict(self._request("GET", "/healthz").json())
