"""The Zenoh protocol between the learner and its simulator workers.

Every message is one frame::

    b"SHPD" | u16 protocol version | 32-byte HMAC-SHA256 | u32 header length | header | body

The header is a small JSON object (message type, job, sender, ids, and for each array its
name, dtype and shape); the body is the arrays' raw bytes, one after another. The MAC
covers the key expression the frame was published on and everything after the MAC, keyed
with the job's secret, so a frame without the secret, or replayed onto another key, is
refused. Episodes travel as all the fields of ``agent.episode.Episode``, read generically
from the dataclass: a field added to ``Episode`` passes through without a protocol change,
as long as learner and workers run the same code (a mismatch is refused, and named). The
supervisor travels as a description (``service.transport.supervisor_spec.SupervisorSpec``), never as
a pickle: a worker rebuilds it from numbers it has checked.
The key expressions are in ``keys.py``, the messages in ``messages.py``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import hmac
import json
import math
import struct
from typing import Any

import numpy as np

from agent.episode import Episode
from agent.policy import PolicySnapshot
from service.transport.messages import (
    Assign,
    EpisodeResult,
    Failure,
    Heartbeat,
    Message,
    Stop,
)
from service.transport.supervisor_spec import SupervisorSpec

PROTOCOL_VERSION = 3
"""2: assignments may carry the supervisor. A version 1 worker would ignore it and run
unsupervised, so the two refuse each other's frames instead. 3: a model supervisor
carries its lookahead (and judges actions), which a version 2 worker would refuse."""
MAGIC = b"SHPD"
_PREFIX = struct.Struct("<4sH32sI")
MAX_HEADER_BYTES = 1 << 20
ALLOWED_DTYPES = frozenset(
    {
        "bool",
        "int8",
        "int16",
        "int32",
        "int64",
        "uint8",
        "uint16",
        "uint32",
        "uint64",
        "float16",
        "float32",
        "float64",
    }
)
"""Plain numeric dtypes only: an object dtype in a frame could not be read without pickle."""


class ProtocolError(ValueError):
    """A frame that is refused; ``reason`` is the counter it is reported under."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


def _episode_kinds() -> dict[str, str]:
    """Episode field -> "array" or the annotation, read from the dataclass itself."""
    kinds = {}
    for f in dataclasses.fields(Episode):
        # A string under postponed annotations, else the type itself.
        name = f.type if isinstance(f.type, str) else getattr(f.type, "__name__", str(f.type))
        kinds[f.name] = "array" if "ndarray" in name else name
    return kinds


def _frame(key: str, secret: bytes, header: dict[str, Any], arrays: dict[str, np.ndarray]) -> bytes:
    specs, chunks = [], []
    for name, array in arrays.items():
        a = np.asarray(array)  # tobytes() is C order; ascontiguousarray would make 0-d arrays 1-d
        if a.dtype.name not in ALLOWED_DTYPES:
            raise TypeError(f"array '{name}' has dtype {a.dtype}, not a plain numeric one")
        specs.append([name, a.dtype.name, list(a.shape)])
        chunks.append(a.tobytes())
    header = {**header, "arrays": specs}
    head = json.dumps(header, separators=(",", ":")).encode()
    rest = struct.pack("<I", len(head)) + head + b"".join(chunks)
    version = struct.pack("<H", PROTOCOL_VERSION)
    mac = hmac.new(secret, key.encode() + b"\0" + version + rest, hashlib.sha256).digest()
    return MAGIC + version + mac + rest


def encode(key: str, secret: bytes, job: str, message: Message) -> bytes:
    """The frame of ``message``, to be published on ``key``."""
    header: dict[str, Any] = {"job": job, "sender": message.sender}
    arrays: dict[str, np.ndarray] = {}
    if isinstance(message, Assign):
        header.update(
            type="assign",
            request_id=message.request_id,
            kind=message.kind,
            task=message.task,
            run_seed=message.run_seed,
            exploration=message.exploration,
            policy_version=message.policy_version,
            policy_digest=message.policy_digest,
            lease_s=message.lease_s,
            episode_ids=message.episode_ids,
            reset_seeds=message.reset_seeds,
            supervisor_digest=message.supervisor_digest,
        )
        if message.policy is not None:
            arrays = {f"policy.{k}": v for k, v in message.policy.to_arrays().items()}
        if message.supervisor is not None:
            header["supervisor"] = message.supervisor.header()
            arrays.update({f"supervisor.{k}": v for k, v in message.supervisor.arrays.items()})
    elif isinstance(message, EpisodeResult):
        scalars: dict[str, Any] = {}
        for name, kind in _episode_kinds().items():
            value = getattr(message.episode, name)
            if kind == "array":
                arrays[name] = value
            else:
                scalars[name] = value.item() if isinstance(value, np.generic) else value
        header.update(type="episode", request_id=message.request_id, fields=scalars)
    elif isinstance(message, Heartbeat):
        header.update(type="heartbeat", episodes_done=message.episodes_done)
    elif isinstance(message, Failure):
        header.update(type="failure", request_id=message.request_id, detail=message.detail)
    elif isinstance(message, Stop):
        header.update(type="stop")
    else:
        raise TypeError(f"not a protocol message: {type(message).__name__}")
    return _frame(key, secret, header, arrays)


def _read_arrays(specs: list[Any], data: bytes, offset: int) -> dict[str, np.ndarray]:
    """The arrays a header lists, read from the body that starts at ``offset``."""
    arrays: dict[str, np.ndarray] = {}
    for spec in specs:
        try:
            name, dtype, shape = spec
            shape = tuple(int(d) for d in shape)
        except (TypeError, ValueError):
            raise ProtocolError("malformed", f"bad array spec {spec!r}") from None
        if (
            not isinstance(name, str)
            or not isinstance(dtype, str)
            or dtype not in ALLOWED_DTYPES
            or any(d < 0 for d in shape)
            or name in arrays
        ):
            raise ProtocolError("malformed", f"bad array spec {spec!r}")
        nbytes = math.prod(shape) * np.dtype(dtype).itemsize  # Python ints: no overflow
        if offset + nbytes > len(data):
            raise ProtocolError("malformed", f"array '{name}' runs past the end of the frame")
        arrays[str(name)] = (
            np.frombuffer(
                data, dtype=dtype, count=nbytes // np.dtype(dtype).itemsize, offset=offset
            )
            .reshape(shape)
            .copy()
        )
        offset += nbytes
    if offset != len(data):
        raise ProtocolError("malformed", f"{len(data) - offset} bytes after the last array")
    return arrays


def _unframe(key: str, secret: bytes, data: bytes) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    if len(data) < _PREFIX.size:
        raise ProtocolError("malformed", f"{len(data)} bytes is shorter than a frame's prefix")
    magic, version, mac, head_len = _PREFIX.unpack_from(data)
    if magic != MAGIC:
        raise ProtocolError("malformed", "not a Shepherd frame")
    if version != PROTOCOL_VERSION:
        raise ProtocolError("version", f"protocol version {version}, expected {PROTOCOL_VERSION}")
    signed = key.encode() + b"\0" + data[4:6] + data[38:]
    if not hmac.compare_digest(mac, hmac.new(secret, signed, hashlib.sha256).digest()):
        raise ProtocolError("auth", "the MAC does not match the job's secret")
    if head_len > MAX_HEADER_BYTES or _PREFIX.size + head_len > len(data):
        raise ProtocolError("malformed", f"header length {head_len} does not fit the frame")
    try:
        header = json.loads(data[_PREFIX.size : _PREFIX.size + head_len])
    except (ValueError, UnicodeDecodeError):
        raise ProtocolError("malformed", "the header is not JSON") from None
    if not isinstance(header, dict) or not isinstance(header.get("arrays"), list):
        raise ProtocolError("malformed", "the header is not an object with an array list")
    return header, _read_arrays(header["arrays"], data, _PREFIX.size + head_len)


def _field(header: dict[str, Any], name: str, kind: type | tuple[type, ...]) -> Any:
    value = header.get(name)
    if not isinstance(value, kind) or (isinstance(value, bool) and kind is int):
        raise ProtocolError("malformed", f"field '{name}' is missing or not {kind}")
    return value


def _int_list(header: dict[str, Any], name: str) -> list[int]:
    values = _field(header, name, list)
    if not all(isinstance(v, int) and not isinstance(v, bool) for v in values):
        raise ProtocolError("malformed", f"field '{name}' is not a list of integers")
    return values


def _decode_episode(header: dict[str, Any], arrays: dict[str, np.ndarray]) -> Episode:
    kinds = _episode_kinds()
    scalars = _field(header, "fields", dict)
    got = set(arrays) | set(scalars)
    if got != set(kinds):
        missing, extra = sorted(set(kinds) - got), sorted(got - set(kinds))
        raise ProtocolError(
            "invalid", f"episode fields differ from this Episode: missing {missing}, extra {extra}"
        )
    values: dict[str, Any] = {}
    for name, kind in kinds.items():
        if kind == "array":
            if name not in arrays:
                raise ProtocolError("invalid", f"episode field '{name}' must be an array")
            values[name] = arrays[name]
            continue
        value = scalars.get(name)
        ok = {
            "int": isinstance(value, int) and not isinstance(value, bool),
            "bool": isinstance(value, bool),
            "float": isinstance(value, int | float) and not isinstance(value, bool),
        }.get(kind, not isinstance(value, dict | list))
        if name not in scalars or not ok:
            raise ProtocolError("invalid", f"episode field '{name}' is not a {kind}")
        values[name] = float(value) if kind == "float" else value
    return Episode(**values)


def decode(key: str, secret: bytes, job: str, data: bytes) -> Message:
    """The message in a frame received on ``key``; ``ProtocolError`` names why not."""
    try:
        return _decode(key, secret, job, data)
    except ProtocolError:
        raise
    except Exception as exc:  # a frame is untrusted input: no surprise in it may escape
        raise ProtocolError("malformed", f"{type(exc).__name__}: {exc}") from None


def _decode(key: str, secret: bytes, job: str, data: bytes) -> Message:
    header, arrays = _unframe(key, secret, data)
    if header.get("job") != job:
        raise ProtocolError("foreign", f"a frame of job {header.get('job')!r}, not {job!r}")
    sender = _field(header, "sender", str)
    kind = header.get("type")
    if kind == "episode":
        request_id = _field(header, "request_id", int)
        return EpisodeResult(sender, request_id, _decode_episode(header, arrays))
    if kind == "heartbeat":
        return Heartbeat(sender, _field(header, "episodes_done", int))
    if kind == "failure":
        return Failure(sender, _field(header, "request_id", int), _field(header, "detail", str))
    if kind == "stop":
        return Stop(sender)
    if kind == "assign":
        return _decode_assign(sender, header, arrays)
    raise ProtocolError("malformed", f"unknown message type {kind!r}")


def _split_arrays(arrays: dict[str, np.ndarray]) -> dict[str, dict[str, np.ndarray]]:
    """An assignment's arrays by owner: ``policy.*`` and ``supervisor.*``."""
    owners: dict[str, dict[str, np.ndarray]] = {"policy": {}, "supervisor": {}}
    for name, array in arrays.items():
        owner, _, rest = name.partition(".")
        if owner not in owners or not rest:
            raise ProtocolError("invalid", f"an assignment's array '{name}' belongs to nothing")
        owners[owner][rest] = array
    return owners


def _decode_supervisor(
    header: dict[str, Any], arrays: dict[str, np.ndarray]
) -> tuple[str | None, SupervisorSpec | None]:
    digest = header.get("supervisor_digest", False)
    if digest is not None and not isinstance(digest, str):
        raise ProtocolError("malformed", "field 'supervisor_digest' is missing or not a string")
    if "supervisor" not in header:
        if arrays:
            raise ProtocolError("invalid", "supervisor arrays without a supervisor spec")
        return digest, None
    if digest is None:
        raise ProtocolError("invalid", "a supervisor spec without its digest")
    try:
        return digest, SupervisorSpec.from_wire(header["supervisor"], arrays)
    except ValueError as exc:
        raise ProtocolError("invalid", f"supervisor spec: {exc}") from None


def _decode_assign(sender: str, header: dict[str, Any], arrays: dict[str, np.ndarray]) -> Assign:
    owners = _split_arrays(arrays)
    policy = None
    if owners["policy"]:
        try:
            policy = PolicySnapshot.from_arrays(owners["policy"])
        except (KeyError, ValueError, TypeError) as exc:
            raise ProtocolError("invalid", f"the policy's arrays are incomplete: {exc}") from None
    supervisor_digest, supervisor = _decode_supervisor(header, owners["supervisor"])
    exploration = _field(header, "exploration", dict)
    work = _field(header, "kind", str)
    ids, seeds = _int_list(header, "episode_ids"), _int_list(header, "reset_seeds")
    if work not in ("train", "eval") or (work == "eval" and len(seeds) != len(ids)):
        raise ProtocolError(
            "invalid", f"a {work!r} assignment of {len(ids)} ids, {len(seeds)} seeds"
        )
    return Assign(
        sender=sender,
        request_id=_field(header, "request_id", int),
        kind=work,
        task=_field(header, "task", str),
        run_seed=_field(header, "run_seed", int),
        exploration={str(k): float(v) for k, v in exploration.items()},
        policy_version=_field(header, "policy_version", int),
        policy_digest=_field(header, "policy_digest", str),
        lease_s=float(_field(header, "lease_s", (int, float))),
        episode_ids=ids,
        reset_seeds=seeds,
        policy=policy,
        supervisor_digest=supervisor_digest,
        supervisor=supervisor,
    )
