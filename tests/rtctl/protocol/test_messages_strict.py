"""Every field of every payload schema is strict: a JSON integer field takes a JSON integer, a number
field a JSON number, a string field a string, a boolean field true/false; long digit runs are
refused with a reason before Python converts them."""

from __future__ import annotations

import json
import typing

import pytest

from rtctl.protocol import messages as m

ROT = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
VALID: dict[type, dict] = {
    m.CommandMessage: {"seq": 7, "text": "AA3", "sender": "console"},
    m.VoiceCommandMessage: {"seq": 7, "text": "alpha alpha three", "sender": "speech", "command": "AA3",
                            "confidence": 0.9, "audio_end_time_s": 1766016000.5},
    m.SafetyMessage: {"seq": 7, "reason": "pedal", "sender": "safety-console"},
    m.RegistrationLiveMessage: {"time_s": 1766016000.5, "rotation": ROT, "translation_mm": [1.0, 2.0, 3.0],
                                "fre_mm": 0.3, "markers_used": 3,
                                "markers": [{"id": 0, "epipolar_error_px": 0.12},
                                            {"id": 7, "epipolar_error_px": 0},
                                            {"id": 23, "epipolar_error_px": 0.3}]},
    m.RobotStateMessage: {"time_s": 1.5, "tcp_pose": [0.1] * 6, "target_pose": [0.1] * 6,
                          "correction_mm": [0.0, 0.0, 0.0], "safety_state": "idle", "loop": {"cycles": 3.0}},
    m.SafetyStateMessage: {"state": "idle", "reason": "r", "code": "c", "since_s": 1.5},
    m.EventMessage: {"time_s": 1.5, "kind": "info", "code": "c", "message": "m", "details": {"a": 1}},
    m.PlanActiveMessage: {"time_s": 1.5, "hole": "FG", "depth_index": 2, "target_mm": [1.0, 2.0, 3.0],
                          "needle_axis": [0.0, 0.0, 1.0], "target_pose_base": [0.1] * 6, "active": True},
}
# what each kind of field must refuse (the lenient coercions pydantic would otherwise do)
WRONG = {
    int: ["123", 12.0, True, " 7 ", None],
    float: ["1.5", True, " 1 ", None],
    str: [5, 1.5, True, None, ["x"]],
    bool: [1, 0, "true", "yes", None],
}


def _schemas():
    return [c for c in vars(m).values()
            if isinstance(c, type) and issubclass(c, m.Message) and c is not m.Message]


def test_every_schema_has_a_valid_example_here():
    assert set(_schemas()) == set(VALID), "a new payload schema needs a row in VALID"
    for model, data in VALID.items():
        m.decode(model, json.dumps(data))  # the examples themselves pass


def _scalar_kind(annotation) -> type | None:
    """int / float / str / bool of a field (through Annotated and Optional), else None."""
    args = typing.get_args(annotation)
    if typing.get_origin(annotation) is typing.Annotated:
        return _scalar_kind(args[0])
    if args and type(None) in args:  # X | None
        rest = [a for a in args if a is not type(None)]
        return _scalar_kind(rest[0]) if len(rest) == 1 else None
    return annotation if annotation in (int, float, str, bool) else None


def _nested_model(annotation):
    """The model of a ``list[Model]`` field (through Annotated), else None."""
    if typing.get_origin(annotation) is typing.Annotated:
        return _nested_model(typing.get_args(annotation)[0])
    if typing.get_origin(annotation) is list:
        (inner,) = typing.get_args(annotation)
        if isinstance(inner, type) and issubclass(inner, m.BaseModel):
            return inner
    return None


def _with(data: dict, path: tuple, value) -> dict:
    """A copy of ``data`` with the field at ``path`` (names and list indices) replaced by ``value``."""
    out = json.loads(json.dumps(data))
    node = out
    for p in path[:-1]:
        node = node[p]
    node[path[-1]] = value
    return out


def _fields(model, data: dict, prefix: tuple = ()):
    """(path, field) of every scalar field, walking into the first element of list-of-model fields."""
    for name, field in model.model_fields.items():
        inner = _nested_model(field.annotation)
        if inner is not None:
            assert data.get(name), f"{model.__name__}.{name}: the VALID example needs an element to walk"
            yield from _fields(inner, data[name][0], prefix + (name, 0))
        else:
            yield prefix + (name,), field


def _cases():
    for model, data in VALID.items():
        for path, field in _fields(model, data):
            kind = _scalar_kind(field.annotation)
            if kind is typing.Literal or kind is None:
                continue
            for bad in WRONG[kind]:
                if bad is None and not field.is_required() and field.default is None:
                    continue
                dotted = ".".join(str(p) for p in path)
                yield pytest.param(model, path, bad, id=f"{model.__name__}.{dotted}={bad!r}")


CASES = list(_cases())


def test_cases_cover_the_integer_fields():
    names = {(c.values[0].__name__, ".".join(str(p) for p in c.values[1])) for c in CASES}
    for want in [("CommandMessage", "seq"), ("SafetyMessage", "seq"), ("VoiceCommandMessage", "seq"),
                 ("RegistrationLiveMessage", "markers_used"), ("PlanActiveMessage", "depth_index"),
                 ("PlanActiveMessage", "active"), ("VoiceCommandMessage", "confidence"),
                 ("RegistrationLiveMessage", "markers.0.id"),
                 ("RegistrationLiveMessage", "markers.0.epipolar_error_px")]:
        assert want in names


@pytest.mark.parametrize("model,path,bad", CASES)
def test_a_scalar_field_of_the_wrong_json_type_is_refused_with_its_name(model, path, bad):
    with pytest.raises(m.MessageError) as err:
        m.decode(model, json.dumps(_with(VALID[model], path, bad)).encode())
    assert err.value.code == "invalid"
    assert ".".join(str(p) for p in path) in str(err.value)  # the error names the field, nested ones by path


def test_live_markers_refuse_repeated_ids_negative_errors_and_more_used_than_listed():
    base = VALID[m.RegistrationLiveMessage]
    for bad, words in [
        (_with(base, ("markers", 1, "id"), 0), "distinct"),
        (_with(base, ("markers", 0, "epipolar_error_px"), -0.1), "epipolar_error_px"),
        (_with(base, ("markers_used",), 4), "markers_used 4 exceeds"),
        (_with(base, ("markers", 0, "colour"), "red"), "colour"),
    ]:
        with pytest.raises(m.MessageError) as err:
            m.decode(m.RegistrationLiveMessage, json.dumps(bad))
        assert words in str(err.value)
    # a disc-marker rig names no markers: the list may be left out
    m.decode(m.RegistrationLiveMessage, json.dumps({k: v for k, v in base.items() if k != "markers"}))


@pytest.mark.parametrize("model,name", [(mod, n) for mod, d in VALID.items() for n, v in d.items()
                                        if isinstance(v, list) and not isinstance(v[0], dict)])
def test_a_list_field_refuses_strings_and_booleans_inside(model, name):
    value = VALID[model][name]
    inner = ["1.0"] * len(value) if not isinstance(value[0], list) else [["1.0"] * 3] * 3
    with pytest.raises(m.MessageError):
        m.decode(model, json.dumps(dict(VALID[model], **{name: inner})))
    inner = [True] * len(value) if not isinstance(value[0], list) else [[True] * 3] * 3
    with pytest.raises(m.MessageError):
        m.decode(model, json.dumps(dict(VALID[model], **{name: inner})))


def test_an_integer_is_a_valid_json_number():
    msg = m.decode(m.VoiceCommandMessage, json.dumps(dict(VALID[m.VoiceCommandMessage], confidence=1)))
    assert msg.confidence == 1.0


@pytest.mark.parametrize("digits", [41, 4301, 60_000])
def test_a_huge_integer_is_refused_with_a_reason_not_a_valueerror(digits):
    payload = b'{"seq": ' + b"9" * digits + b', "text": "AA3"}'
    with pytest.raises(m.MessageError) as err:
        m.decode(m.CommandMessage, payload)
    assert err.value.code in ("number_too_long", "too_large")
    assert "digits" in str(err.value) or "bytes" in str(err.value)


@pytest.mark.parametrize("digits", [41, 4301, 20_000])
def test_a_huge_integer_within_the_size_limit_is_refused_as_too_long(digits):
    payload = (
        '{"time_s": 1.5, "kind": "info", "code": "c", "message": "m", "details": {"n": -'
        + "1" * digits
        + "}}"
    )
    with pytest.raises(m.MessageError) as err:
        m.decode(m.EventMessage, payload)
    assert err.value.code == "number_too_long" and f"{digits} digits" in str(err.value)


def test_digits_inside_a_string_are_not_a_number():
    m.decode(m.EventMessage, '{"time_s": 1.5, "kind": "info", "code": "c", "message": "' + "1" * 500 + '"}')


@pytest.mark.parametrize("model", [m.CommandMessage, m.VoiceCommandMessage, m.SafetyMessage,
                                   m.RegistrationLiveMessage])
def test_a_command_payload_beyond_its_size_is_refused_before_decoding(model):
    payload = b'{"seq": 1, "text": "' + b"a" * model.max_bytes + b'"}'
    with pytest.raises(m.MessageError) as err:
        m.decode(model, payload)
    assert err.value.code == "too_large" and model.__name__ in str(err.value)
