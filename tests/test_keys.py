"""Key-expression builders, selectors, parsers and name validation, checked against Zenoh's own
key-expression engine (``zenoh.KeyExpr``: no session needed for the algebra)."""
from __future__ import annotations

import pytest
import zenoh
from hypothesis import given, settings
from hypothesis import strategies as st

from intentd.protocol import keys

P = keys.DEFAULT_PREFIX

SUBJECT_BUILDERS = {
    "hand": (keys.hand_key, keys.hand_selector),
    "gaze": (keys.gaze_key, keys.gaze_selector),
    "goals": (keys.goals_key, keys.goals_selector),
    "prediction": (keys.prediction_key, keys.prediction_selector),
    "belief": (keys.belief_key, keys.belief_selector),
    "robot/state": (keys.robot_state_key, keys.robot_state_selector),
    "robot/event": (keys.robot_event_key, keys.robot_event_selector),
}
DAEMON_BUILDERS = {
    "status": (keys.status_key, keys.status_selector),
    "errors": (keys.errors_key, keys.errors_selector),
    "alive": (keys.alive_key, keys.alive_selector),
}


def test_key_layout_is_the_documented_one():
    assert keys.hand_key(P, "alice") == "intentd/alice/hand"
    assert keys.gaze_key(P, "alice") == "intentd/alice/gaze"
    assert keys.goals_key(P, "alice") == "intentd/alice/goals"
    assert keys.prediction_key(P, "alice") == "intentd/alice/prediction"
    assert keys.belief_key(P, "alice") == "intentd/alice/belief"
    assert keys.robot_state_key(P, "alice") == "intentd/alice/robot/state"
    assert keys.robot_event_key(P, "alice") == "intentd/alice/robot/event"
    assert keys.goal_set_key(P, "table-4") == "intentd/goals/table-4"
    assert keys.status_key(P, "d1") == "intentd/@daemon/d1/status"
    assert keys.errors_key(P, "d1") == "intentd/@daemon/d1/errors"
    assert keys.alive_key(P, "d1") == "intentd/@daemon/d1/alive"
    assert keys.hand_selector(P) == "intentd/*/hand"
    assert keys.goal_set_selector(P) == "intentd/goals/*"
    assert keys.status_selector(P) == "intentd/@daemon/*/status"
    assert keys.hand_key("lab/cell-2", "bob") == "lab/cell-2/bob/hand"


@pytest.mark.parametrize("kind", list(SUBJECT_BUILDERS))
def test_subject_keys_are_canonical_zenoh_keys_matched_by_their_selector(kind):
    build, select = SUBJECT_BUILDERS[kind]
    key = build(P, "alice")
    assert str(zenoh.KeyExpr(key)) == key  # valid and already canonical
    assert zenoh.KeyExpr(select(P)).includes(key)
    assert keys.parse_subject(P, key, kind) == "alice"
    # no other subject kind's selector sees this key
    for other, (_, other_select) in SUBJECT_BUILDERS.items():
        if other != kind:
            assert not zenoh.KeyExpr(other_select(P)).intersects(key)
            assert keys.parse_subject(P, key, other) is None


@pytest.mark.parametrize("kind", list(DAEMON_BUILDERS))
def test_daemon_keys_are_invisible_to_subject_wildcards(kind):
    build, select = DAEMON_BUILDERS[kind]
    key = build(P, "d1")
    assert str(zenoh.KeyExpr(key)) == key
    assert zenoh.KeyExpr(select(P)).includes(key)
    assert keys.parse_daemon_id(P, key, kind) == "d1"
    for _, subject_select in SUBJECT_BUILDERS.values():
        assert not zenoh.KeyExpr(subject_select(P)).intersects(key)
    assert not zenoh.KeyExpr(f"{P}/*/*/{kind}").intersects(key)  # '@daemon' is verbatim


def test_named_goal_sets_never_parse_as_a_subject():
    # a goal set named like a kind lands under the subject wildcard; the parser refuses it
    key = keys.goal_set_key(P, "hand")
    assert zenoh.KeyExpr(keys.hand_selector(P)).intersects(key)
    assert keys.parse_subject(P, key, "hand") is None
    assert keys.parse_goal_set(P, key) == "hand"
    with pytest.raises(keys.InvalidName, match="reserved"):
        keys.hand_key(P, "goals")


@pytest.mark.parametrize(
    "name, fragment",
    [
        ("", "empty"),
        ("a*", "forbidden"),
        ("a$b", "forbidden"),
        ("a?b", "forbidden"),
        ("a#b", "forbidden"),
        ("a/b", "forbidden"),
        ("a b", "forbidden"),
        ("a\tb", "forbidden"),
        ("a\x00", "forbidden"),
        ("@x", "'@'"),
        ("x" * (keys.MAX_NAME_BYTES + 1), "longer"),
        ("é" * (keys.MAX_NAME_BYTES // 2 + 1), "longer"),  # the limit is in UTF-8 bytes
        (7, "str"),
        (None, "str"),
    ],
)
def test_invalid_names_are_refused_with_a_clear_message(name, fragment):
    for validate in (keys.validate_subject, keys.validate_goal_set, keys.validate_daemon_id):
        with pytest.raises(keys.InvalidName, match=fragment):
            validate(name)
    assert not keys.is_valid_name(name)
    with pytest.raises(keys.InvalidName):
        keys.hand_key(P, name)


def test_names_at_the_limit_and_unicode_are_accepted():
    assert keys.validate_subject("x" * keys.MAX_NAME_BYTES)
    assert keys.hand_key(P, "josé-02") == "intentd/josé-02/hand"
    assert keys.validate_goal_set("kitchen.10") == "kitchen.10"


@pytest.mark.parametrize(
    "prefix", ["", "/intentd", "intentd/", "a//b", "a/*", "a/**", "@x", "a/@b", "x" * 200, "/".join("a" * 9)]
)
def test_invalid_prefixes_are_refused(prefix):
    with pytest.raises(keys.InvalidName):
        keys.validate_prefix(prefix)
    with pytest.raises(keys.InvalidName):
        keys.hand_selector(prefix)


def test_non_string_prefix_is_refused_clearly():
    for prefix in (None, 3, ["intentd"], b"intentd"):
        with pytest.raises(keys.InvalidName, match="must be a str"):
            keys.validate_prefix(prefix)


def test_unknown_kinds_are_a_programming_error():
    with pytest.raises(ValueError, match="unknown subject key kind"):
        keys.subject_key(P, "alice", "status")
    with pytest.raises(ValueError, match="unknown daemon key kind"):
        keys.daemon_key(P, "d1", "hand")


@pytest.mark.parametrize(
    "key",
    [
        "intentd/alice/gaze",
        "intentd/alice/bob/hand",
        "intentd//hand",
        "intentd/hand",
        "other/alice/hand",
        "intentdx/alice/hand",
        "intentd/@daemon/hand",
        "intentd/*/hand",
        "intentd/goals/hand",
        "",
        None,
        b"intentd/alice/hand",
    ],
)
def test_parse_subject_returns_none_for_other_keys(key):
    assert keys.parse_subject(P, key, "hand") is None


def test_parsers_reject_the_wrong_shape():
    assert keys.parse_goal_set(P, "intentd/goals/a/b") is None
    assert keys.parse_goal_set(P, "intentd/goals/") is None
    assert keys.parse_goal_set(P, "intentd/alice/goals") is None
    assert keys.parse_daemon_id(P, "intentd/@daemon/d1/status", "alive") is None
    assert keys.parse_daemon_id(P, "intentd/@daemon/@d1/status", "status") is None
    assert keys.parse_subject(P, "intentd/alice/robot/state", "robot/state") == "alice"
    assert keys.parse_subject(P, "intentd/alice/robot/state", "hand") is None


name_chars = st.characters(codec="utf-8", exclude_categories=("Cs",))


@settings(max_examples=300, deadline=None, derandomize=True, database=None)
@given(st.text(name_chars, min_size=0, max_size=70))
def test_validator_agrees_with_zenoh_and_round_trips(name):
    """Every name we accept is a key chunk Zenoh accepts verbatim, and parses back to itself."""
    if keys.is_valid_name(name) and name not in keys.RESERVED_SUBJECTS:
        key = keys.hand_key(P, name)
        assert str(zenoh.KeyExpr(key)) == key
        assert zenoh.KeyExpr(keys.hand_selector(P)).includes(key)
        assert keys.parse_subject(P, key, "hand") == name
    else:
        with pytest.raises(keys.InvalidName):
            keys.hand_key(P, name)
        assert keys.parse_subject(P, f"{P}/{name}/hand", "hand") is None
