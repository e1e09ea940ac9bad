"""Golden test vectors (protocol/vectors/*.json) in both directions, and the worked examples of
PROTOCOL.md against them.

Each vector file holds cases ``{"name", "hex", "decoded"}`` (``"canonical": false`` when the
payload is valid but not what the encoder writes, e.g. an integer time or an unknown key) and
``{"name", "hex", "error", "field"}``. Checks: decode(hex) == decoded; for canonical cases
encode(decoded) == hex byte for byte; invalid hex is refused with exactly that reason.

The vectors are written by hand below (wire maps packed with msgpack directly, expected decoded
values spelled out independently of the decoder). Regenerate after a deliberate change with
``python tests/test_vectors.py --write``: it refuses to write vectors the decoder disagrees with.
"""
from __future__ import annotations

import json
import math
import re
import struct
import sys
from pathlib import Path

import msgpack
import pytest

from intentd.protocol import messages as m

ROOT = Path(__file__).resolve().parents[1]
VECTORS = ROOT / "protocol" / "vectors"
PROTOCOL_MD = ROOT / "protocol" / "PROTOCOL.md"


def load_vectors() -> dict[str, dict]:
    return {path.stem: json.loads(path.read_text()) for path in sorted(VECTORS.glob("*.json"))}


def all_cases():
    for kind, doc in load_vectors().items():
        for case in doc["cases"]:
            yield pytest.param(kind, case, id=f"{kind}/{case['name']}")


@pytest.mark.parametrize("kind, case", list(all_cases()))
def test_vector(kind, case):
    data = bytes.fromhex(case["hex"])
    decoded = m.DECODERS[kind](data)
    if "error" in case:
        assert isinstance(decoded, m.DecodeError), decoded
        assert decoded.reason == case["error"], decoded
        assert decoded.field == case.get("field"), decoded
        return
    assert not isinstance(decoded, m.DecodeError), decoded
    assert m.to_dict(decoded) == case["decoded"]
    assert m.decode_any(data) == decoded
    rebuilt = m.from_dict(case["decoded"])
    assert rebuilt == decoded
    if case.get("canonical", True):
        assert m.encode(rebuilt).hex() == case["hex"]
        assert m.encode(decoded).hex() == case["hex"]
    else:  # re-encoding gives the canonical form of the same message
        assert m.encode(decoded).hex() != case["hex"]
        assert m.DECODERS[kind](m.encode(decoded)) == decoded


def test_every_kind_has_valid_and_invalid_vectors_and_every_reason_is_covered():
    vectors = load_vectors()
    assert set(vectors) == set(m.DECODERS)
    seen = set()
    for kind, doc in vectors.items():
        assert doc["kind"] == kind and doc["v"] == m.SCHEMA_VERSION
        valid = [c for c in doc["cases"] if "decoded" in c]
        invalid = [c for c in doc["cases"] if "error" in c]
        assert len(valid) >= 1 and len(invalid) >= 1, kind
        assert len({c["name"] for c in doc["cases"]}) == len(doc["cases"]), f"duplicate names in {kind}"
        seen |= {c["error"] for c in invalid}
    # too-large needs a 64 KiB payload and unknown-kind only arises in decode_any: unit-tested
    assert seen == set(m.REASONS) - {"internal-error", "too-large", "unknown-kind"}


EXAMPLE = re.compile(r"<!-- vector (?P<kind>[\w-]+)/(?P<name>[\w-]+) -->\s*```text\n(?P<hex>[0-9a-f\s]+?)```"
                     r"(?:\s*```json\n(?P<json>.*?)```)?", re.S)


def test_protocol_md_examples_are_the_vectors():
    text = PROTOCOL_MD.read_text()
    vectors = {kind: {c["name"]: c for c in doc["cases"]} for kind, doc in load_vectors().items()}
    examples = list(EXAMPLE.finditer(text))
    kinds = {match["kind"] for match in examples}
    assert kinds == set(m.DECODERS), "PROTOCOL.md lacks a worked example of some message"
    for match in examples:
        case = vectors[match["kind"]][match["name"]]
        assert "".join(match["hex"].split()) == case["hex"], match["name"]
        if match["json"] is not None:
            shown = json.loads(match["json"])
            assert shown == case.get("decoded", {"error": case.get("error"), "field": case.get("field")})


def test_protocol_md_documents_every_field_reason_and_key():
    import dataclasses

    from intentd.protocol import keys

    text = PROTOCOL_MD.read_text()
    sections = re.split(r"\n### 4\.\d+ ", text)
    for kind, cls in m.MESSAGE_TYPES.items():
        section = next(s for s in sections if s.startswith(f"`{kind}`"))
        documented = section if cls is not m.Belief else section + next(s for s in sections if s.startswith("`prediction`"))
        for f in dataclasses.fields(cls):
            if f.name not in ("t", "seq"):
                assert f"`{f.name}`" in documented, (kind, f.name)
    for f in dataclasses.fields(m.Forecast):
        assert f"| `{f.name}` |" in text, f.name
    table = text.split("## 6.")[1].split("## 7.")[0]
    for reason in set(m.REASONS) - {"internal-error"}:
        assert f"| `{reason}` |" in table, reason
    for kind in keys.SUBJECT_KINDS:
        assert f"`{{prefix}}/{{subject}}/{kind}`" in text, kind
    for kind in keys.DAEMON_KINDS:
        assert f"`{{prefix}}/@daemon/{{daemon_id}}/{kind}`" in text, kind


# --- vector sources -------------------------------------------------------------------------------


def f8(shape, values):
    return {"dtype": "f8", "shape": list(shape), "data": struct.pack(f"<{len(values)}d", *values)}


def f4(shape, values):
    return {"dtype": "f4", "shape": list(shape), "data": struct.pack(f"<{len(values)}f", *values)}


def nest(shape, values):
    """Nested lists of ``values`` in C order."""
    if len(shape) == 1:
        return list(values)
    step = len(values) // shape[0]
    return [nest(shape[1:], values[i * step : (i + 1) * step]) for i in range(shape[0])]


def entropy(prob):
    return -sum(p * math.log(p) for p in prob if p > 0)


LANDMARKS = [[round(0.30 + 0.01 * i, 2), round(-0.05 + 0.005 * i, 3), round(0.80 - 0.002 * i, 3)] for i in range(21)]


def hand_cases():
    head = {"v": 1, "kind": "hand"}
    yield "point-minimal", {**head, "t": 12.5, "seq": 7, "p": [0.1, -0.2, 0.9]}
    yield "point-full", {**head, "t": 1700000000.25, "seq": 8, "p": [0.42, 0.0, 0.87], "conf": 0.95,
                         "frame": "world", "reach": "start"}
    yield "landmarks", {**head, "t": 12.5, "seq": 9, "landmarks": LANDMARKS}
    yield "reach-end", {**head, "t": 14.0, "seq": 60, "p": [0.6, 0.1, 0.8], "reach": "end"}
    yield "integer-time-unknown-key-nil-conf", (
        {**head, "t": 3, "seq": 0, "p": [1, 0, 0], "conf": None, "future": {"x": 1}},
        {**head, "t": 3.0, "seq": 0, "p": [1.0, 0.0, 0.0]},
    )
    yield "nan-coordinate", ({**head, "t": 1.0, "seq": 1, "p": [0.1, math.nan, 0.3]}, "not-finite", "p")
    yield "infinite-time", ({**head, "t": math.inf, "seq": 1, "p": [0.1, 0.2, 0.3]}, "not-finite", "t")
    yield "bool-time", ({**head, "t": True, "seq": 1, "p": [0.1, 0.2, 0.3]}, "bad-type", "t")
    yield "beyond-100m", ({**head, "t": 1.0, "seq": 1, "p": [120.0, 0.2, 0.3]}, "out-of-range", "p")
    yield "negative-seq", ({**head, "t": 1.0, "seq": -3, "p": [0.1, 0.2, 0.3]}, "out-of-range", "seq")
    yield "float-seq", ({**head, "t": 1.0, "seq": 3.0, "p": [0.1, 0.2, 0.3]}, "bad-type", "seq")
    yield "extra-nesting", ({**head, "t": 1.0, "seq": 1, "p": [[0.1, 0.2, 0.3]]}, "bad-shape", "p")
    yield "twenty-landmarks", ({**head, "t": 1.0, "seq": 1, "landmarks": LANDMARKS[:20]}, "bad-shape", "landmarks")
    yield "no-position", ({**head, "t": 1.0, "seq": 1, "conf": 0.5}, "missing-field", "p")
    yield "conf-above-one", ({**head, "t": 1.0, "seq": 1, "p": [0.1, 0.2, 0.3], "conf": 1.5}, "out-of-range", "conf")
    yield "unknown-reach", ({**head, "t": 1.0, "seq": 1, "p": [0.1, 0.2, 0.3], "reach": "go"}, "bad-value", "reach")
    yield "version-2", ({"v": 2, "kind": "hand", "t": 1.0, "seq": 1, "p": [0.1, 0.2, 0.3]}, "unknown-version", "v")
    yield "gaze-on-hand-decoder", ({"v": 1, "kind": "gaze", "t": 1.0, "seq": 1, "valid": False}, "wrong-kind", "kind")
    yield "no-version", ({"kind": "hand", "t": 1.0, "seq": 1, "p": [0.1, 0.2, 0.3]}, "missing-field", "v")
    yield "not-a-map", ([1.0, 2, [0.1, 0.2, 0.3]], "bad-type", None)
    yield "trailing-byte", (RAW, msgpack.packb({**head, "t": 1.0, "seq": 1, "p": [0.1, 0.2, 0.3]}) + b"\xc0",
                            "malformed-msgpack", None)
    yield "truncated", (RAW, msgpack.packb({**head, "t": 1.0, "seq": 1, "p": [0.1, 0.2, 0.3]})[:-4],
                        "malformed-msgpack", None)


RAW = object()  # marks a case given as raw bytes
CANONICAL = object()  # marks a valid case whose decoded form differs from its wire map (array maps)


def gaze_cases():
    head = {"v": 1, "kind": "gaze"}
    yield "point", {**head, "t": 5.0, "seq": 100, "valid": True, "p": [0.55, 0.12, 0.76]}
    yield "ray", {**head, "t": 5.011, "seq": 101, "valid": True, "origin": [0.0, -0.3, 1.55], "dir": [0.0, 0.6, -0.8]}
    yield "blink", {**head, "t": 5.022, "seq": 102, "valid": False}
    yield "unnormalised-ray", (
        {**head, "t": 5.0, "seq": 103, "valid": True, "origin": [0.0, 0.0, 1.5], "dir": [0, 3, -4]},
        {**head, "t": 5.0, "seq": 103, "valid": True, "origin": [0.0, 0.0, 1.5], "dir": [0.0, 0.6, -0.8]},
    )
    yield "blink-with-sentinel-coordinates", (
        {**head, "t": 5.0, "seq": 104, "valid": False, "p": [-99999.0, -99999.0, -99999.0]},
        {**head, "t": 5.0, "seq": 104, "valid": False},
    )
    yield "zero-direction", ({**head, "t": 5.0, "seq": 1, "valid": True, "origin": [0.0, 0.0, 1.5],
                              "dir": [0.0, 0.0, 0.0]}, "out-of-range", "dir")
    yield "origin-without-dir", ({**head, "t": 5.0, "seq": 1, "valid": True, "origin": [0.0, 0.0, 1.5]},
                                 "missing-field", "dir")
    yield "no-valid", ({**head, "t": 5.0, "seq": 1, "p": [0.5, 0.1, 0.7]}, "missing-field", "valid")
    yield "valid-as-integer", ({**head, "t": 5.0, "seq": 1, "valid": 1, "p": [0.5, 0.1, 0.7]}, "bad-type", "valid")
    yield "valid-without-coordinates", ({**head, "t": 5.0, "seq": 1, "valid": True}, "missing-field", "p")


GOALS = [[0.6, 0.25, 0.0], [0.6, -0.25, 0.0], [0.8, 0.0, 0.1]]


def goals_cases():
    head = {"v": 1, "kind": "goals", "t": 0.0, "seq": 0}
    yield "three-goals", {**head, "name": "table", "ids": ["red", "green", "blue"], "positions": GOALS}
    yield "positions-as-array-map", (
        {**head, "name": "table", "ids": ["red", "green", "blue"], "positions": f8((3, 3), sum(GOALS, []))},
        {**head, "name": "table", "ids": ["red", "green", "blue"], "positions": GOALS},
    )
    yield "duplicate-ids", ({**head, "name": "table", "ids": ["red", "red", "blue"], "positions": GOALS},
                            "bad-value", "ids")
    yield "positions-for-two-of-three", ({**head, "name": "table", "ids": ["red", "green", "blue"],
                                          "positions": GOALS[:2]}, "bad-shape", "positions")
    yield "no-goals", ({**head, "name": "table", "ids": [], "positions": []}, "out-of-range", "ids")
    yield "name-with-slash", ({**head, "name": "lab/table", "ids": ["red"], "positions": GOALS[:1]},
                              "bad-value", "name")


PROB = [0.625, 0.25, 0.125]
MEAN = [0.3, 0.0, 0.8, 0.35, 0.05, 0.8, 0.3, 0.0, 0.8, 0.33, -0.04, 0.8]  # G=2, S=2
MIXTURE = [0.3, 0.0, 0.8, 0.34, 0.01, 0.8]
COV = [0.0004, 0.0, 0.0, 0.0, 0.0004, 0.0, 0.0, 0.0, 0.0009] * 4


def prediction_head(kind="prediction", prob=PROB, ids=("red", "green", "blue")):
    return {"v": 1, "kind": kind, "t": 12.5, "seq": 7, "subject": "alice", "goal_set": "table", "ids": list(ids),
            "prob": list(prob), "map": ids[prob.index(max(prob))], "entropy": entropy(prob), "state": "reaching"}


TAIL = {"proc_us": 212.0, "overrun": False, "stamp": 1700000000.5}


def prediction_cases():
    yield "without-forecast", {**prediction_head(), **TAIL}
    two = prediction_head(prob=[0.75, 0.25], ids=("red", "green"))
    forecast = {"dt": 0.05, "mean": f8((2, 2, 3), MEAN), "cov": f8((2, 2, 3, 3), COV), "mixture": f8((2, 3), MIXTURE)}
    plain = {"dt": 0.05, "mean": nest((2, 2, 3), MEAN), "cov": nest((2, 2, 3, 3), COV), "mixture": nest((2, 3), MIXTURE)}
    yield "with-forecast", ({**two, "forecast": forecast, **TAIL}, {**two, "forecast": plain, **TAIL}, CANONICAL)
    no_cov = {k: v for k, v in forecast.items() if k != "cov"}
    plain_no_cov = {k: v for k, v in plain.items() if k != "cov"}
    yield "forecast-without-cov", ({**two, "forecast": no_cov, **TAIL}, {**two, "forecast": plain_no_cov, **TAIL},
                                   CANONICAL)
    halves = {"dt": 0.05, "mean": f4((2, 2, 3), [0.5, 0.25, 1.0] * 4), "mixture": f4((2, 3), [0.5, 0.25, 1.0] * 2)}
    yield "forecast-as-f4", (
        {**two, "forecast": halves, **TAIL},
        {**two, "forecast": {"dt": 0.05, "mean": nest((2, 2, 3), [0.5, 0.25, 1.0] * 4),
                             "mixture": nest((2, 3), [0.5, 0.25, 1.0] * 2)}, **TAIL},
    )
    yield "forecast-as-nested-lists", ({**two, "forecast": plain_no_cov, **TAIL}, {**two, "forecast": plain_no_cov, **TAIL})
    yield "prob-sums-to-0.9", ({**prediction_head(), "prob": [0.5, 0.25, 0.15], **TAIL}, "bad-value", "prob")
    yield "map-not-arg-max", ({**prediction_head(), "map": "blue", **TAIL}, "bad-value", "map")
    yield "entropy-inconsistent", ({**prediction_head(), "entropy": 0.5, **TAIL}, "bad-value", "entropy")
    yield "mean-data-too-short", ({**two, "forecast": {**no_cov, "mean": {**no_cov["mean"], "data": no_cov["mean"]["data"][:-8]}},
                                   **TAIL}, "bad-shape", "forecast.mean")
    yield "mean-dtype-f2", ({**two, "forecast": {**no_cov, "mean": {**no_cov["mean"], "dtype": "f2"}}, **TAIL},
                            "bad-value", "forecast.mean.dtype")
    yield "unknown-state", ({**prediction_head(), "state": "walking", **TAIL}, "bad-value", "state")


def belief_cases():
    head = prediction_head(kind="belief")
    log_prob = [math.log(p) for p in PROB]
    yield "after-24-steps", {**head, **TAIL, "steps": 24, "log_prob": log_prob}
    yield "log-prob-disagrees", ({**head, **TAIL, "steps": 24, "log_prob": [-1.0, -1.0, -1.0]}, "bad-value", "log_prob")


STATUS = {"v": 1, "kind": "status", "t": 60.0, "seq": 12, "daemon": "cell-1", "uptime_s": 60.0, "samples": 7200,
          "predictions": 7190, "malformed": 3, "overruns": 1, "drops": 2, "gaps": 4, "out_of_order": 1,
          "errors": {"bad-type": 1, "not-finite": 2}, "subjects": ["alice", "bob"],
          "latency_us": {"p50": 140.0, "p99": 610.0, "max": 1900.0},
          "model": {"dt": 0.05, "goals": 3, "kind": "inverse-lqr"}}


def status_cases():
    yield "two-subjects", STATUS
    yield "no-p99", ({**STATUS, "latency_us": {"p50": 140.0, "max": 1900.0}}, "missing-field", "latency_us.p99")
    yield "negative-counter", ({**STATUS, "drops": -1}, "out-of-range", "drops")


def error_cases():
    head = {"v": 1, "kind": "error", "t": 12.6, "seq": 3}
    yield "not-finite-hand", {**head, "reason": "not-finite", "field": "p", "key": "intentd/alice/hand",
                              "detail": "nan is not finite", "count": 2}
    yield "malformed-no-field", {**head, "reason": "malformed-msgpack", "key": "intentd/bob/gaze",
                                 "detail": "ExtraData: unpack(b) received extra data.", "count": 1}
    yield "count-zero", ({**head, "reason": "bad-type", "key": "intentd/alice/hand", "detail": "", "count": 0},
                         "out-of-range", "count")


def robot_state_cases():
    head = {"v": 1, "kind": "robot-state", "t": 20.0, "seq": 2000}
    joints = [0.0, -0.5, 0.0, -2.0, 0.0, 1.5, 0.75]
    yield "approach", {**head, "joints": joints, "gripper": 0.04, "holding": False, "phase": "approach",
                       "takeover": [0.55, 0.05, 0.95]}
    yield "holding-no-takeover", {**head, "joints": joints, "gripper": 0.0, "holding": True, "phase": "deliver"}
    yield "gripper-beyond-one", ({**head, "joints": joints, "gripper": 2.0, "holding": False, "phase": "idle"},
                                 "out-of-range", "gripper")


def robot_event_cases():
    head = {"v": 1, "kind": "robot-event", "t": 20.0, "seq": 15}
    yield "plan", {**head, "event": "plan", "goal": "red", "p": [0.55, 0.05, 0.95], "time": 20.75}
    yield "miss", {**head, "event": "miss", "goal": "green", "p": [0.6, -0.2, 0.9], "time": 21.5}
    yield "unknown-event", ({**head, "event": "wave", "goal": "red", "p": [0.5, 0.0, 0.9], "time": 21.0},
                            "bad-value", "event")


def label_cases():
    head = {"v": 1, "kind": "label", "t": 31.25, "seq": 4}
    yield "goal", {**head, "goal": "red", "reset": False}
    yield "goal-without-reset", ({**head, "goal": "red"}, {**head, "goal": "red", "reset": False})
    yield "reset", {**head, "reset": True}
    yield "neither", ({**head}, "missing-field", "goal")
    yield "reset-with-goal", ({**head, "goal": "red", "reset": True}, "bad-value", "goal")


SOURCES = {
    "label": label_cases,
    "hand": hand_cases, "gaze": gaze_cases, "goals": goals_cases, "prediction": prediction_cases,
    "belief": belief_cases, "status": status_cases, "error": error_cases,
    "robot-state": robot_state_cases, "robot-event": robot_event_cases,
}


def build(kind: str) -> dict:
    cases = []
    for name, spec in SOURCES[kind]():
        if isinstance(spec, dict):  # canonical: the wire map is also the decoded form
            cases.append({"name": name, "hex": msgpack.packb(spec).hex(), "decoded": spec})
        elif len(spec) == 3 and spec[2] is CANONICAL:  # canonical bytes, arrays shown as lists
            wire, decoded, _ = spec
            cases.append({"name": name, "hex": msgpack.packb(wire).hex(), "decoded": decoded})
        elif len(spec) == 2:  # valid but not canonical
            wire, decoded = spec
            cases.append({"name": name, "hex": msgpack.packb(wire).hex(), "decoded": decoded, "canonical": False})
        else:
            if spec[0] is RAW:
                _, data, reason, field = spec
            else:
                wire, reason, field = spec
                data = msgpack.packb(wire)
            cases.append({"name": name, "hex": data.hex(), "error": reason, "field": field})
    return {"kind": kind, "v": 1, "cases": cases}


def write() -> None:
    VECTORS.mkdir(exist_ok=True)
    for kind in SOURCES:
        doc = build(kind)
        for case in doc["cases"]:  # refuse to write what the decoder disagrees with
            result = m.DECODERS[kind](bytes.fromhex(case["hex"]))
            if "error" in case:
                assert isinstance(result, m.DecodeError) and (result.reason, result.field) == (case["error"], case["field"]), (kind, case["name"], result)
            else:
                assert not isinstance(result, m.DecodeError), (kind, case["name"], result)
                assert m.to_dict(result) == case["decoded"], (kind, case["name"], m.to_dict(result))
                assert (m.encode(result).hex() == case["hex"]) == case.get("canonical", True), (kind, case["name"])
        # one case a line: diffs show which vector changed
        lines = ",\n".join("  " + json.dumps(case) for case in doc["cases"])
        (VECTORS / f"{kind}.json").write_text(
            f'{{"kind": {json.dumps(kind)}, "v": {doc["v"]}, "cases": [\n{lines}\n]}}\n'
        )


def markdown(kind: str, name: str) -> str:
    """The PROTOCOL.md block of one vector."""
    case = next(c for c in build(kind)["cases"] if c["name"] == name)
    lines = [case["hex"][i : i + 64] for i in range(0, len(case["hex"]), 64)]
    shown = case.get("decoded", {"error": case.get("error"), "field": case.get("field")})
    return (f"<!-- vector {kind}/{name} -->\n```text\n" + "\n".join(lines) + "\n```\n\n```json\n"
            + json.dumps(shown) + "\n```\n")


if __name__ == "__main__":
    if sys.argv[1:] == ["--write"]:
        write()
    elif sys.argv[1:2] == ["--markdown"]:
        print(markdown(sys.argv[2], sys.argv[3]))
    else:
        sys.exit("usage: python tests/test_vectors.py --write | --markdown KIND NAME")
