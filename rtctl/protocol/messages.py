"""Payload schemas of every key expression, decoded strictly.

Payloads are JSON objects.  Anything that does not decode and validate raises
:class:`MessageError` with a reason code and a sentence naming what was wrong;
the caller refuses the message and records it, never half-applying it.

Validation is strict: a JSON integer field takes a JSON integer only (not
``"123"``, ``12.0``, ``true`` or ``" 7 "``), a number field a JSON number (an
integer is a number; a boolean or a string is not), a string field a JSON
string, a boolean field ``true`` / ``false``.  Integer literals longer than
:data:`MAX_INT_DIGITS` digits are refused before Python converts them (the
conversion's cost grows with the square of the length).
"""

from __future__ import annotations

import json
import math
from typing import Annotated, Any, ClassVar, Literal, TypeVar

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

MAX_PAYLOAD_BYTES = 64 * 1024  # commands are small; a huge payload is refused before parsing
# no field of any schema needs more than 19 digits (seq <= 2**63 - 1); far below Python's 4300-digit limit
MAX_INT_DIGITS = 40

FiniteFloat = Annotated[float, Field(allow_inf_nan=False)]
Vec3 = Annotated[list[FiniteFloat], Field(min_length=3, max_length=3)]
Pose6 = Annotated[list[FiniteFloat], Field(min_length=6, max_length=6)]  # x, y, z m; rotation vector rad


class MessageError(ValueError):
    """A payload that does not decode or validate."""

    def __init__(self, code: str, message: str):
        super().__init__(message)
        self.code = code


class Message(BaseModel):
    max_bytes: ClassVar[int] = MAX_PAYLOAD_BYTES  # larger payloads are refused before decoding
    # lax for messages built in Python (numpy numbers from the producers); decode() validates strictly
    model_config = ConfigDict(extra="forbid", strict=False, frozen=True)


class CommandMessage(Message):
    """Operator command typed on a console: ``seq`` increases per sender."""

    max_bytes: ClassVar[int] = 2048  # text <= 200 and sender <= 64 characters (6 UTF-8 bytes each at most)

    seq: int = Field(ge=0, le=2**63 - 1)
    text: str = Field(min_length=1, max_length=200)
    sender: str = Field("console", min_length=1, max_length=64)


class VoiceCommandMessage(CommandMessage):
    """Recognised voice command from the speech node."""

    sender: str = Field("speech", min_length=1, max_length=64)
    command: str = Field(min_length=1, max_length=64)  # canonical written form ("AA3", "stop")
    confidence: float = Field(ge=0.0, le=1.0)
    audio_end_time_s: FiniteFloat  # wall-clock time (s since epoch) the utterance ended


class SafetyMessage(Message):
    """Stop or reset from the safety officer's console or pedal."""

    max_bytes: ClassVar[int] = 2048

    seq: int = Field(ge=0, le=2**63 - 1)
    reason: str = Field("", max_length=200)
    sender: str = Field("safety-console", min_length=1, max_length=64)


class LiveMarker(BaseModel):
    """One marker located by the stereo pair for a live registration."""

    model_config = ConfigDict(extra="forbid", strict=False, frozen=True)

    id: int = Field(ge=0, le=2**31 - 1)  # printed ArUco / AprilTag ID
    epipolar_error_px: float = Field(ge=0.0, allow_inf_nan=False)  # RMS over the marker's four corners


class RegistrationLiveMessage(Message):
    """Live registration from marker tracking (plan -> robot base).

    ``time_s`` is the capture time of the stereo pair (wall clock, s since epoch); ``markers`` the
    printed markers located in it, each with its epipolar error (empty for unnamed disc markers).
    """

    max_bytes: ClassVar[int] = 8192  # 64 markers of ~60 bytes each plus the pose

    time_s: FiniteFloat
    rotation: Annotated[list[Vec3], Field(min_length=3, max_length=3)]
    translation_mm: Vec3
    fre_mm: float = Field(ge=0.0, allow_inf_nan=False)
    markers_used: int = Field(ge=3, le=64)
    markers: Annotated[list[LiveMarker], Field(max_length=64)] = Field(default_factory=list)

    @field_validator("markers")
    @classmethod
    def _distinct_ids(cls, v: list[LiveMarker]) -> list[LiveMarker]:
        ids = [m.id for m in v]
        if len(set(ids)) != len(ids):
            raise ValueError(f"marker IDs must be distinct, got {ids}")
        return v

    @model_validator(mode="after")
    def _used_among_located(self):
        if self.markers and self.markers_used > len(self.markers):
            raise ValueError(
                f"markers_used {self.markers_used} exceeds the {len(self.markers)} markers listed"
            )
        return self

    @field_validator("rotation")
    @classmethod
    def _orthonormal(cls, r: list[list[float]]) -> list[list[float]]:
        import numpy as np

        m = np.asarray(r, dtype=float)
        orthonormal = np.abs(m @ m.T - np.eye(3)).max() <= 1e-3
        if not orthonormal or not math.isclose(float(np.linalg.det(m)), 1.0, abs_tol=1e-3):
            raise ValueError("rotation must be a proper rotation matrix (orthonormal, det +1)")
        return r


class RobotStateMessage(Message):
    time_s: FiniteFloat
    tcp_pose: Pose6
    target_pose: Pose6 | None = None
    correction_mm: Vec3 = Field(default_factory=lambda: [0.0, 0.0, 0.0])
    safety_state: str = ""
    loop: dict[str, float] = Field(default_factory=dict)


class SafetyStateMessage(Message):
    state: Literal["idle", "armed", "moving", "stopped"]
    reason: str = ""
    code: str = ""
    since_s: FiniteFloat


class EventMessage(Message):
    time_s: FiniteFloat
    kind: Literal["refusal", "fault", "transition", "stop", "info"]
    code: str
    message: str
    details: dict[str, Any] = Field(default_factory=dict)


M = TypeVar("M", bound=Message)


def _bounded_int(digits: str) -> int:
    """json's integer conversion, refusing long digit runs first: int() of one is quadratic in its
    length and above 4300 digits raises a ValueError of its own (no field needs 40 digits)."""
    if len(digits.lstrip("-")) > MAX_INT_DIGITS:
        raise MessageError(
            "number_too_long", f"an integer of {len(digits.lstrip('-'))} digits (more than {MAX_INT_DIGITS})"
        )
    return int(digits)


def decode(model: type[M], payload: bytes | str) -> M:
    """Decode a JSON payload into ``model``.

    Raises
    ------
    MessageError
        ``too_large``, ``not_json``, ``not_object`` or ``invalid`` (with the
        field names and what was wrong).
    """
    raw = bytes(payload) if isinstance(payload, (bytes, bytearray, memoryview)) else str(payload).encode(
        "utf-8", "surrogatepass"
    )
    limit = model.max_bytes
    if len(raw) > limit:
        raise MessageError("too_large", f"payload of {len(raw)} bytes exceeds {limit} for {model.__name__}")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise MessageError("not_json", f"payload is not UTF-8: {exc}") from None
    try:
        data = json.loads(text, parse_int=_bounded_int)
    except MessageError:
        raise
    except (ValueError, RecursionError) as exc:  # JSONDecodeError is a ValueError
        raise MessageError("not_json", f"payload is not JSON: {exc}") from None
    if not isinstance(data, dict):
        raise MessageError("not_object", f"payload must be a JSON object, got {type(data).__name__}")
    try:
        return model.model_validate(data, strict=True)
    except ValidationError as err:
        parts = []
        for e in err.errors():
            loc = ".".join(str(p) for p in e["loc"]) or "(root)"
            parts.append(f"{loc}: {e['msg']}")
        raise MessageError("invalid", f"{model.__name__}: " + "; ".join(parts)) from None


def encode(message: Message) -> bytes:
    """JSON bytes of ``message``."""
    return message.model_dump_json().encode("utf-8")


class PlanActiveMessage(Message):
    """The selected needle path and seed target (seed/plan/active, rtctl -> AR).

    ``hole`` is column then row ("FG"), ``depth_index`` the target on that path
    (1-based), ``target_mm`` the target in the plan frame (mm), ``needle_axis``
    the unit insertion direction in the plan frame, ``target_pose_base`` the
    target pose in the robot base frame (x, y, z m; rotation vector rad) when a
    registration is known.  ``active`` false clears the selection.
    """

    time_s: FiniteFloat  # wall-clock time (s since epoch) of the selection
    hole: str = Field(pattern=r"^[A-Z]{2}$")
    depth_index: int = Field(ge=1, le=26)
    target_mm: Vec3
    needle_axis: Vec3
    target_pose_base: Pose6 | None = None
    active: bool = True

    @field_validator("needle_axis")
    @classmethod
    def _unit(cls, v: list[float]) -> list[float]:
        if not math.isclose(math.sqrt(sum(x * x for x in v)), 1.0, abs_tol=1e-3):
            raise ValueError("needle_axis must be a unit vector")
        return v
