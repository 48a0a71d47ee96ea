"""Typed Python client of the CLARE HTTP API over httpx.

Responses are read into the dataclasses of ``clare_client.models``; any non-2xx answer becomes a
ClientError carrying the server's stable error code (``clare_client.protocol``), and a network failure
becomes one with the code ``connection_error`` or ``timeout``.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import tarfile
import tempfile
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, TypeVar

import httpx
import numpy as np

from clare_client import msgpack_numpy
from clare_client.keepalive import KeepAlive, KeepAliveTimeout, KeepAliveUnavailable
from clare_client.models import (
    Adapter,
    ApiKey,
    CreatedKey,
    Dataset,
    Discriminator,
    Evaluation,
    EvaluationJob,
    EvaluationJobState,
    LayerRouting,
    Policy,
    PretrainingJob,
    SocketMetadata,
    Stage,
    StageSummary,
    Timing,
    decode,
)
from clare_client.protocol import (
    FINAL,
    IMAGE_PREFIX,
    JSON,
    MSGPACK,
    NEXT_CURSOR,
    STATE_KEY,
    JobStatus,
    StageStatus,
)
from clare_client.socket import ActSocket, SocketRefused, SocketTimeout, SocketUnavailable, socket_url

Encoding = Literal["json", "msgpack"]
ActTransport = Literal["http", "websocket"]
DEFAULT_TIMEOUT_S = 30.0
UPLOAD_TIMEOUT_S = 600.0
SOCKET_RETRY_S = 30.0  # after a websocket could not be opened, acts go by HTTP this long

Model = TypeVar("Model")

log = logging.getLogger("clare.client")


class ClientError(Exception):
    """A failed request: ``status`` is the HTTP status (None without an answer), ``code`` the server's
    machine-readable error code."""

    def __init__(self, status: int | None, code: str, message: str) -> None:
        super().__init__(f"{code}: {message}" if status is None else f"HTTP {status} {code}: {message}")
        self.status = status
        self.code = code
        self.message = message


class StageFailedError(ClientError):
    """``wait_for_stage`` saw the stage end as failed or cancelled; ``stage`` is its last state."""

    def __init__(self, stage: Stage) -> None:
        super().__init__(None, f"stage_{stage.status}", f"stage {stage.index} {stage.status}: {stage.error}")
        self.stage = stage


@dataclass
class ActResult:
    """One action chunk with what the server said about it; ``latency_ms`` is the client's round trip."""

    policy: str
    model_version: int
    actions: np.ndarray  # (H, action_dim) float32, dataset units
    routing: dict[str, LayerRouting]
    novelty: float | None  # in [0, 1]; None for a base model
    novel: bool | None  # novelty >= novelty_threshold
    novelty_threshold: float
    ignored_features: list[str]  # features sent that the policy does not use
    timing: Timing
    latency_ms: float = 0.0


def _error_from(status: int, reason: str, body: bytes) -> ClientError:
    """The ClientError of a non-2xx answer: the server's error code, or ``http_error`` and the text."""
    try:
        detail = json.loads(body)["error"]
        return ClientError(status, str(detail["code"]), str(detail["message"]))
    except (ValueError, KeyError, TypeError):
        text = body[:300].decode("utf-8", "replace") or reason
        return ClientError(status, "http_error", text)


def _auth_header(api_key: str | None) -> dict[str, str]:
    return {"Authorization": f"Bearer {api_key}"} if api_key else {}


def _archive(directory: Path, scratch: Path) -> Path:
    """A directory (LeRobot dataset, checkpoint) as a .tar.gz with its files under one top folder."""
    path = scratch / f"{directory.name or 'upload'}.tar.gz"
    with tarfile.open(path, "w:gz") as archive:
        archive.add(directory, arcname=directory.name or "upload")
    return path


class ClareClient:
    """One connection pool to one CLARE server, authenticated with a bearer key.

    ``transport`` replaces the network (an ``httpx.MockTransport``, or the app's ASGI transport in
    tests); ``timeout`` bounds every request except uploads, which get ``upload_timeout``.
    ``act_transport="websocket"`` sends msgpack ``act`` calls over one persistent connection per
    policy (``act_metadata`` is its handshake), and over HTTP when it cannot be opened. Over
    HTTP, act POSTs go on a kept-alive connection per thread without httpx (clare_client.keepalive:
    about 0.5 ms less per call), unless ``transport`` replaces the network.
    """

    def __init__(
        self,
        base_url: str,
        api_key: str | None = None,
        *,
        timeout: float = DEFAULT_TIMEOUT_S,
        upload_timeout: float | None = UPLOAD_TIMEOUT_S,
        transport: httpx.BaseTransport | None = None,
        act_transport: ActTransport = "http",
    ) -> None:
        self.upload_timeout = upload_timeout
        self._auth = _auth_header(api_key)
        self._http = httpx.Client(base_url=base_url.rstrip("/"), timeout=timeout, transport=transport)
        self._owns_http = True
        # act POSTs on a lean kept-alive connection (clare_client.keepalive), unless the network is
        # replaced, in which case they go where everything else goes
        self._keepalive = None if transport is not None else KeepAlive(base_url, self._auth, timeout)
        self._init_sockets(act_transport, timeout)

    @classmethod
    def from_httpx(
        cls, http: httpx.Client, api_key: str | None = None, act_transport: ActTransport = "http"
    ) -> ClareClient:
        """Send through an existing httpx client (e.g. FastAPI's TestClient), which stays the caller's."""
        client = cls.__new__(cls)
        client.upload_timeout = None  # the wrapped client's own timeout applies
        client._auth = _auth_header(api_key)
        client._http = http
        client._owns_http = False
        client._keepalive = None
        timeout = http.timeout.read
        client._init_sockets(act_transport, DEFAULT_TIMEOUT_S if timeout is None else timeout)
        return client

    def _init_sockets(self, act_transport: ActTransport, timeout: float) -> None:
        if act_transport not in ("http", "websocket"):
            raise ValueError(f"act_transport must be http or websocket, got {act_transport!r}")
        self.act_transport = act_transport
        self._socket_timeout = timeout
        self._sockets: dict[str, ActSocket] = {}
        self._sockets_lock = threading.Lock()
        self._socket_retry_at = math.inf if act_transport == "http" else 0.0  # monotonic seconds

    def __enter__(self) -> ClareClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        with self._sockets_lock:
            for socket in self._sockets.values():
                socket.close()
            self._sockets.clear()
        if self._keepalive is not None:
            self._keepalive.close()
        if self._owns_http:
            self._http.close()

    # -- plumbing ----------------------------------------------------------------------------------

    def _request(self, method: str, path: str, **kwargs: Any) -> httpx.Response:
        headers = {**self._auth, **kwargs.pop("headers", {})}
        try:
            response = self._http.request(method, path, headers=headers, **kwargs)
        except httpx.TimeoutException as error:
            raise ClientError(None, "timeout", f"{method} {path} timed out: {error}") from error
        except httpx.TransportError as error:
            raise ClientError(None, "connection_error", f"{method} {path}: {error}") from error
        if response.status_code >= 400:
            raise _error_from(response.status_code, response.reason_phrase, response.content)
        return response

    def _get(self, path: str, model: type[Model]) -> Model:
        return decode(model, self._request("GET", path).json())

    def _list(self, path: str, model: type[Model], query: Mapping[str, str] | None = None) -> list[Model]:
        """Every item of a list route, page after page (``X-Next-Cursor``), each page asked with
        ``query``."""
        items: list[Model] = []
        params: dict[str, str] = dict(query or {})
        while True:
            response = self._request("GET", path, params=params)
            items += [decode(model, item) for item in response.json()]
            cursor = response.headers.get(NEXT_CURSOR)
            if not cursor:
                return items
            params = {**(query or {}), "cursor": cursor}

    def _post(self, path: str, model: type[Model], body: Mapping[str, Any] | None = None) -> Model:
        return decode(model, self._request("POST", path, json=body or {}).json())

    def _upload(self, path: str, file: Path, form: Mapping[str, str], model: type[Model]) -> Model:
        """POST ``file`` (a directory is sent as a .tar.gz) as the multipart field ``file``."""
        file = Path(file)
        if not file.exists():
            raise ClientError(None, "file_not_found", f"{file} does not exist")
        timeout = {} if self.upload_timeout is None else {"timeout": self.upload_timeout}
        with tempfile.TemporaryDirectory(prefix="clare-upload-") as scratch:
            sent = _archive(file, Path(scratch)) if file.is_dir() else file
            with sent.open("rb") as handle:
                response = self._request(
                    "POST",
                    path,
                    data=dict(form),
                    files={"file": (sent.name, handle)},
                    **timeout,
                )
        return decode(model, response.json())

    # -- health ------------------------------------------------------------------------------------

    def health(self) -> dict[str, Any]:
        return dict(self._request("GET", "/healthz").json())

    def ready(self) -> dict[str, Any]:
        """Readiness; a server that is not ready raises ClientError with code ``not_ready``."""
        return dict(self._request("GET", "/readyz").json())

    def metrics(self) -> str:
        """The Prometheus text exposition."""
        return self._request("GET", "/metrics").text

    # -- policies ----------------------------------------------------------------------------------

    def create_policy(
        self,
        name: str,
        feature_schema: Mapping[str, Any],
        *,
        preset: str = "tiny",
        overrides: Mapping[str, Any] | None = None,
        clare_preset: str = "small",
        clare_overrides: Mapping[str, Any] | None = None,
        description: str = "",
        seed: int = 0,
    ) -> Policy:
        """A policy with a freshly initialised base model (admin)."""
        body = {
            "name": name,
            "description": description,
            "feature_schema": dict(feature_schema),
            "preset": preset,
            "overrides": dict(overrides or {}),
            "clare_preset": clare_preset,
            "clare_overrides": dict(clare_overrides or {}),
            "seed": seed,
        }
        return self._post("/v1/policies", Policy, body)

    def import_policy(
        self,
        name: str,
        checkpoint: Path,
        *,
        clare_preset: str = "small",
        clare_overrides: Mapping[str, Any] | None = None,
        description: str = "",
    ) -> Policy:
        """A policy from a checkpoint directory or archive, e.g. what ``clare pretrain`` wrote, or an
        export archive of any service (admin)."""
        form = {
            "name": name,
            "description": description,
            "clare_preset": clare_preset,
            "clare_overrides": json.dumps(dict(clare_overrides or {})),
        }
        return self._upload("/v1/policies/import", checkpoint, form, Policy)

    def list_policies(self) -> list[Policy]:
        return self._list("/v1/policies", Policy)

    def get_policy(self, policy: str) -> Policy:
        return self._get(f"/v1/policies/{policy}", Policy)

    def export_version(self, policy: str, version: int, path: Path) -> Path:
        """Download version ``version`` as an export archive to ``path`` (operator); ``import_policy``
        of any service takes it back."""
        timeout = {} if self.upload_timeout is None else {"timeout": self.upload_timeout}
        response = self._request("GET", f"/v1/policies/{policy}/versions/{version}/export", **timeout)
        path = Path(path)
        path.write_bytes(response.content)
        return path

    # -- pre-training ------------------------------------------------------------------------------

    def start_pretraining(
        self,
        name: str,
        datasets: Sequence[Path],
        *,
        preset: str = "tiny",
        steps: int = 3000,
        batch_size: int = 64,
        obs: str = "state",
        state_keys: Sequence[str] = (),
        overrides: Mapping[str, Any] | None = None,
        clare_preset: str = "small",
        clare_overrides: Mapping[str, Any] | None = None,
        description: str = "",
        seed: int = 0,
    ) -> PretrainingJob:
        """Queue a worker to pre-train a new base policy ``name`` from ``datasets`` (directories are sent
        as .tar.gz) for a robot no base fits (admin)."""
        form = {
            "name": name,
            "description": description,
            "preset": preset,
            "steps": str(steps),
            "batch_size": str(batch_size),
            "obs": obs,
            "state_keys": ",".join(state_keys),
            "overrides": json.dumps(dict(overrides or {})),
            "clare_preset": clare_preset,
            "clare_overrides": json.dumps(dict(clare_overrides or {})),
            "seed": str(seed),
        }
        timeout = {} if self.upload_timeout is None else {"timeout": self.upload_timeout}
        with tempfile.TemporaryDirectory(prefix="clare-upload-") as scratch, contextlib.ExitStack() as stack:
            files = []
            for index, path in enumerate(Path(p) for p in datasets):
                if not path.exists():
                    raise ClientError(None, "file_not_found", f"{path} does not exist")
                (Path(scratch) / str(index)).mkdir()
                sent = _archive(path, Path(scratch) / str(index)) if path.is_dir() else path
                files.append(("files", (sent.name, stack.enter_context(sent.open("rb")))))
            response = self._request("POST", "/v1/pretraining", data=form, files=files, **timeout)
        return decode(PretrainingJob, response.json())

    def get_pretraining(self, job_id: int) -> PretrainingJob:
        return self._get(f"/v1/pretraining/{job_id}", PretrainingJob)

    def wait_for_pretraining(
        self,
        job_id: int,
        *,
        poll: float = 2.0,
        timeout: float | None = None,
        on_progress: Callable[[PretrainingJob], None] | None = None,
    ) -> PretrainingJob:
        """Poll the job until it is done (its policy exists); ClientError ``pretraining_failed`` if it
        fails, TimeoutError after ``timeout`` seconds."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            job = self.get_pretraining(job_id)
            if on_progress is not None:
                on_progress(job)
            if job.status == JobStatus.DONE:
                return job
            if job.status == JobStatus.FAILED:
                raise ClientError(
                    None, "pretraining_failed", f"pre-training job {job_id} failed: {job.error}"
                )
            if deadline is not None and time.monotonic() >= deadline:
                raise TimeoutError(f"pre-training job {job_id} still {job.status} after {timeout:.0f} s")
            time.sleep(poll if deadline is None else max(0.0, min(poll, deadline - time.monotonic())))

    # -- datasets ----------------------------------------------------------------------------------

    def upload_dataset(self, policy: str, path: Path) -> Dataset:
        """Upload a LeRobot v3 dataset (directory or archive) or an HDF5 file (operator)."""
        return self._upload(f"/v1/policies/{policy}/datasets", path, {}, Dataset)

    def list_datasets(self, policy: str) -> list[Dataset]:
        return self._list(f"/v1/policies/{policy}/datasets", Dataset)

    def get_dataset(self, policy: str, dataset_id: int) -> Dataset:
        return self._get(f"/v1/policies/{policy}/datasets/{dataset_id}", Dataset)

    # -- stages ------------------------------------------------------------------------------------

    def create_stage(
        self, policy: str, dataset_id: int, hyperparameters: Mapping[str, Any] | None = None
    ) -> Stage:
        """Queue the next stage on a ready dataset (operator); it trains in the background."""
        body = {"dataset_id": dataset_id, "hyperparameters": dict(hyperparameters or {})}
        return self._post(f"/v1/policies/{policy}/stages", Stage, body)

    def list_stages(self, policy: str, *, records: bool = False) -> list[StageSummary]:
        """Every stage with its record's summary; with ``records`` their full records too, which grow
        with the stage count (a late policy's list is then many times larger and slower; ``get_stage``
        reads one stage's)."""
        query = {"include": "record"} if records else None
        return self._list(f"/v1/policies/{policy}/stages", StageSummary, query)

    def get_stage(self, policy: str, n: int) -> Stage:
        return self._get(f"/v1/policies/{policy}/stages/{n}", Stage)

    def cancel_stage(self, policy: str, n: int) -> Stage:
        return self._post(f"/v1/policies/{policy}/stages/{n}/cancel", Stage)

    def wait_for_stage(
        self,
        policy: str,
        n: int,
        *,
        poll: float = 1.0,
        timeout: float | None = None,
        on_progress: Callable[[Stage], None] | None = None,
    ) -> Stage:
        """Poll stage ``n`` until it is ready; ``on_progress`` sees every polled state.

        Raises StageFailedError when it fails or is cancelled, TimeoutError after ``timeout`` seconds.
        """
        if poll <= 0:
            raise ValueError(f"poll must be positive, got {poll}")
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            stage = self.get_stage(policy, n)
            if on_progress is not None:
                on_progress(stage)
            if stage.status == StageStatus.READY:
                return stage
            if stage.status in FINAL:
                raise StageFailedError(stage)
            if deadline is not None and time.monotonic() >= deadline:
                raise TimeoutError(
                    f"stage {n} of {policy!r} still {stage.status} after {timeout:.0f} s ({stage.progress})"
                )
            time.sleep(poll if deadline is None else max(0.0, min(poll, deadline - time.monotonic())))

    # -- what stages added, and evaluations ----------------------------------------------------------

    def list_adapters(self, policy: str) -> list[Adapter]:
        return self._list(f"/v1/policies/{policy}/adapters", Adapter)

    def list_discriminators(self, policy: str) -> list[Discriminator]:
        return self._list(f"/v1/policies/{policy}/discriminators", Discriminator)

    def list_evaluations(self, policy: str) -> list[Evaluation]:
        return self._list(f"/v1/policies/{policy}/evaluations", Evaluation)

    def create_evaluation(
        self,
        policy: str,
        *,
        version: int | None = None,
        rollouts: int = 10,
        max_steps: int = 300,
        seed: int = 0,
    ) -> EvaluationJob:
        """Queue simulated rollouts of a version on every task it learned (run by the worker)."""
        body = {"version": version, "rollouts": rollouts, "max_steps": max_steps, "seed": seed}
        return self._post(f"/v1/policies/{policy}/evaluations", EvaluationJob, body)

    def get_evaluation_job(self, policy: str, job_id: int) -> EvaluationJobState:
        """Where an evaluation job is: queued, running, done (with its success rates) or failed."""
        return self._get(f"/v1/policies/{policy}/evaluations/jobs/{job_id}", EvaluationJobState)

    # -- act ---------------------------------------------------------------------------------------

    def act(
        self,
        policy: str,
        state: np.ndarray | list[float],
        task: str,
        *,
        images: Mapping[str, np.ndarray] | None = None,
        features: Mapping[str, np.ndarray | list[float]] | None = None,
        version: int | None = None,
        seed: int | None = None,
        encoding: Encoding = "msgpack",
    ) -> ActResult:
        """One observation in, one action chunk out (robot). msgpack sends arrays as raw bytes, over the
        persistent connection when the client was made with ``act_transport="websocket"``.

        ``features`` carries the policy's other state keys (e.g. ``observation.environment_state``)."""
        if encoding not in ("json", "msgpack"):
            raise ValueError(f"encoding must be json or msgpack, got {encoding!r}")
        state_array = np.asarray(state, dtype=np.float32)
        observation: dict[str, Any] = {STATE_KEY: state_array}
        for key, value in (features or {}).items():
            observation[key] = np.asarray(value, dtype=np.float32)
        for camera, image in (images or {}).items():
            observation[IMAGE_PREFIX + camera] = np.asarray(image, dtype=np.uint8)
        body = {"observation": observation, "task": task, "version": version, "seed": seed}
        path = f"/v1/policies/{policy}/act"
        start = time.perf_counter()
        payload = self._act_on_socket(policy, body) if encoding == "msgpack" else None
        if payload is None and encoding == "msgpack":
            payload = msgpack_numpy.unpackb(self._post_act(path, msgpack_numpy.packb(body), MSGPACK))
        elif payload is None:
            body["observation"] = {key: value.tolist() for key, value in observation.items()}
            payload = json.loads(self._post_act(path, json.dumps(body).encode(), JSON))
        latency_ms = (time.perf_counter() - start) * 1000
        return ActResult(
            policy=str(payload["policy"]),
            model_version=int(payload["model_version"]),
            actions=np.array(payload["actions"], dtype=np.float32),
            routing={layer: decode(LayerRouting, choice) for layer, choice in payload["routing"].items()},
            novelty=payload["novelty"],
            novel=payload.get("novel"),
            novelty_threshold=float(payload.get("novelty_threshold", 0.5)),
            ignored_features=[str(name) for name in payload.get("ignored_features", [])],
            timing=decode(Timing, payload["timing"]),
            latency_ms=latency_ms,
        )

    def _post_act(self, path: str, content: bytes, content_type: str) -> bytes:
        """The body of a 2xx answer to an act POST, on the kept-alive connection where there is one."""
        if self._keepalive is None:
            headers = {"Content-Type": content_type}
            return self._request("POST", path, content=content, headers=headers).content
        try:
            reply = self._keepalive.post(path, content, content_type)
        except KeepAliveTimeout as error:
            raise ClientError(None, "timeout", f"POST {path} timed out: {error}") from error
        except KeepAliveUnavailable as error:
            raise ClientError(None, "connection_error", f"POST {path}: {error}") from error
        if reply.status >= 400:
            raise _error_from(reply.status, reply.reason, reply.body)
        return reply.body

    def act_metadata(self, policy: str) -> SocketMetadata:
        """What act on ``policy`` answers with now (the version serving, its features and chunk): the
        handshake of the act connection, opened for it when the client acts over the websocket, and
        otherwise (or while none can be opened) the server's answer over HTTP."""
        socket = self._socket(policy) if self.act_transport == "websocket" else None
        if socket is not None:
            return socket.metadata
        return self._get(f"/v1/policies/{policy}/act/metadata", SocketMetadata)

    def _socket(self, policy: str) -> ActSocket | None:
        """The open connection to ``policy``, opened on first use; None (HTTP) for SOCKET_RETRY_S after
        one could not be opened, so a robot goes back to the websocket once the server offers it."""
        with self._sockets_lock:
            socket = self._sockets.get(policy)
            if socket is not None or time.monotonic() < self._socket_retry_at:
                return socket
            url = socket_url(str(self._http.base_url), policy)
            try:
                socket = ActSocket(url, self._auth, self._socket_timeout)
            except SocketRefused as refused:
                error = refused.error
                raise ClientError(None, str(error.get("code")), str(error.get("message"))) from refused
            except SocketUnavailable as error:
                log.warning(
                    "act over the websocket is unavailable (%s); using HTTP for %.0f s", error, SOCKET_RETRY_S
                )
                self._socket_retry_at = time.monotonic() + SOCKET_RETRY_S
                return None
            self._sockets[policy] = socket
            return socket

    def _act_on_socket(self, policy: str, body: dict[str, Any]) -> dict[str, Any] | None:
        """The answer over the persistent connection, reopened once if it broke; None: use HTTP."""
        for _ in range(2):
            socket = self._socket(policy)
            if socket is None:
                return None
            try:
                payload = socket.act(body)
            except SocketTimeout as error:
                self._drop(policy)
                raise ClientError(None, "timeout", f"act on {policy!r}: {error}") from error
            except SocketUnavailable:
                self._drop(policy)
                continue
            if "error" in payload:
                raise ClientError(None, str(payload["error"]["code"]), str(payload["error"]["message"]))
            return payload
        return None

    def _drop(self, policy: str) -> None:
        with self._sockets_lock:
            socket = self._sockets.pop(policy, None)
        if socket is not None:
            socket.close()

    # -- keys --------------------------------------------------------------------------------------

    def create_key(self, role: str, name: str = "") -> CreatedKey:
        """A new API key (admin); its secret is only in this answer."""
        return self._post("/v1/keys", CreatedKey, {"role": role, "name": name})

    def list_keys(self) -> list[ApiKey]:
        return self._list("/v1/keys", ApiKey)

    def revoke_key(self, key_id: int) -> ApiKey:
        return decode(ApiKey, self._request("DELETE", f"/v1/keys/{key_id}").json())
