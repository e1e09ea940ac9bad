"""Rendezvous ownership, the keys and the ``owned`` reply of groups, and subject chunks: the rules
every member computes alone, against the golden vectors of PROTOCOL.md section 13."""
from __future__ import annotations

import hashlib
import re
from collections import Counter
from pathlib import Path

import pytest

from intentd.daemon import sharding as sh
from intentd.daemon.config import ConfigError, apply_overrides, load_config
from intentd.protocol import keys

SECTION = (Path(__file__).resolve().parents[1] / "protocol" / "PROTOCOL.md").read_text().split(
    "## 13. Sharding and groups of daemons")[1]


def golden_rows():
    rows = re.findall(r"^\| `([^`]+)` \| `([0-9a-f]{16})` \| `([0-9a-f]{16})` \| `([0-9a-f]{16})` \| (d\d) \| (d\d) \|$",
                      SECTION, re.M)
    assert len(rows) == 4
    return rows


@pytest.mark.parametrize("row", golden_rows(), ids=lambda r: r[0])
def test_rendezvous_weights_and_owners_are_the_golden_vectors(row):
    subject, w1, w2, w3, owner3, owner2 = row
    for member, hexed in zip(("d1", "d2", "d3"), (w1, w2, w3)):
        assert sh.rendezvous_weight(member, subject) == int(hexed, 16)
        # the documented definition, independently of the implementation
        assert hashlib.blake2b(f"{member}\n{subject}".encode(), digest_size=8).hexdigest() == hexed
    assert sh.owner(subject, ["d3", "d1", "d2"]) == owner3
    assert sh.owner(subject, ["d1", "d3"]) == owner2
    if subject == sh.DISCOVERY:
        assert sh.leader(["d1", "d2", "d3"]) == owner3


def test_owned_reply_is_the_golden_bytes_and_bad_replies_are_no_answer():
    hexed = re.search(r"```text\n([0-9a-f]+)\n```", SECTION)[1]
    assert sh.encode_owned("line-1", "d1", ["bob", "alice"]).hex() == hexed
    assert sh.decode_owned(bytes.fromhex(hexed)) == ("line-1", "d1", ("alice", "bob"))
    import msgpack

    for bad in (b"", b"\xc1", msgpack.packb([1, 2]), msgpack.packb({"group": "g", "daemon": "d"}),
                msgpack.packb({"group": "g", "daemon": "d", "subjects": [1]}),
                msgpack.packb({"group": 3, "daemon": "d", "subjects": []})):
        assert sh.decode_owned(bad) is None


def test_group_keys_are_the_documented_ones_and_parse_back():
    assert sh.member_key("intentd", "d1", "line-1") == "intentd/@daemon/d1/alive/line-1"
    assert sh.member_selector("intentd", "line-1") == "intentd/@daemon/*/alive/line-1"
    assert sh.owned_key("intentd", "d1") == "intentd/@daemon/d1/owned"
    assert sh.owned_selector("intentd") == "intentd/@daemon/*/owned"
    assert sh.announce_key("intentd", "alice") == "intentd/@subject/alice"
    assert sh.announce_selector("intentd", "cell-a-$*") == "intentd/@subject/cell-a-$*"
    for key in ("intentd/@daemon/d1/alive/line-1", "intentd/@daemon/d1/owned", "intentd/@subject/alice"):
        assert f"`{key}`" in SECTION
    assert sh.parse_member("intentd", "line-1", "intentd/@daemon/d7/alive/line-1") == "d7"
    assert sh.parse_member("intentd", "line-1", "intentd/@daemon/d7/alive/line-2") is None
    assert sh.parse_member("intentd", "line-1", "intentd/@daemon/*/alive/line-1") is None
    assert sh.parse_announced("intentd", "intentd/@subject/alice") == "alice"
    assert sh.parse_announced("intentd", "intentd/@subject/goals") is None  # reserved
    assert sh.parse_announced("intentd", "intentd/@subject/a/b") is None
    with pytest.raises(keys.InvalidName):
        sh.announce_key("intentd", "a*")


def test_rendezvous_balances_and_moves_only_what_a_member_wins_or_held():
    subjects = [f"person-{i}" for i in range(3000)]
    three = sh.owners(subjects, ["d1", "d2", "d3"])
    counts = Counter(three.values())
    assert set(counts) == {"d1", "d2", "d3"} and all(800 < n < 1200 for n in counts.values()), counts
    # d4 joins: a subject moves only to d4; d2 leaves: only d2's subjects move
    four = sh.owners(subjects, ["d1", "d2", "d3", "d4"])
    assert all(four[s] in (three[s], "d4") for s in subjects)
    assert 600 < sum(four[s] == "d4" for s in subjects) < 900
    two = sh.owners(subjects, ["d1", "d3"])
    assert all(two[s] == three[s] for s in subjects if three[s] != "d2")
    assert sh.owner("x", []) is None and sh.owner("x", ["only"]) == "only"


@pytest.mark.parametrize("chunk", ["*", "alice", "cell-a-$*", "$*-left", "a$*b$*c", "é-$*"])
def test_subject_chunks_that_name_a_set_of_subjects(chunk):
    assert keys.subjects_chunk_problem(chunk) is None
    assert keys.hand_selector("p", chunk) == f"p/{chunk}/hand"
    cfg = apply_overrides(load_config(), {"daemon.subjects": chunk})
    assert cfg.daemon.subjects == chunk


@pytest.mark.parametrize("chunk", ["", "$*", "a$*$*", "**", "a/b", "a*", "@x", "a b", "a?", "a#", "x" * 65])
def test_subject_chunks_refused_with_the_key_named(chunk):
    assert keys.subjects_chunk_problem(chunk) is not None
    with pytest.raises(keys.InvalidName):
        keys.hand_selector("p", chunk)
    with pytest.raises(ConfigError) as info:
        apply_overrides(load_config(), {"daemon.subjects": chunk})
    assert info.value.key == "daemon.subjects"


def test_group_names_are_key_chunks():
    assert apply_overrides(load_config(), {"daemon.group": "line-1"}).daemon.group == "line-1"
    for bad in ("a/b", "*", "@g", "a b"):
        with pytest.raises(ConfigError) as info:
            apply_overrides(load_config(), {"daemon.group": bad})
        assert info.value.key == "daemon.group"
