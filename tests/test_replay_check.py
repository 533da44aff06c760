"""`cellguard replay TRACE --check` on a real recorded run: passes untouched, fails naming the cycle when tampered."""

import json
import shutil

import pytest
from mcap.writer import Writer

from conftest import ROOT, TWO_ARM, cellguard, free_port
from services.common.trace import META_SUMMARY, read_info, read_messages


@pytest.fixture(scope="module")
def trace(tmp_path_factory):
    path = tmp_path_factory.mktemp("trace") / "two_arm.mcap"
    out = cellguard("run", TWO_ARM, "--record", path, "--duration", "8", "--listen", f"tcp/127.0.0.1:{free_port()}", "--json")
    assert out.returncode == 0, out.stderr[-3000:]
    return path


def check(path, cwd=ROOT, env=None):
    return cellguard("replay", path, "--check", cwd=cwd, env=env)


def test_untouched_trace_checks_equal(trace):
    out = check(trace)
    assert out.returncode == 0, out.stderr
    line = out.stdout.strip()
    counts = [int(w) for w in line.replace(",", " ").split() if w.isdigit()]
    assert line.startswith("replay --check:") and all(n > 50 for n in counts[:3]), line


def test_the_trace_is_self_contained(trace, tmp_path):
    # a copy, checked from another folder with an empty cache: the cell and its tool meshes come from the trace
    copy = tmp_path / "copy.mcap"
    shutil.copy(trace, copy)
    out = check(copy, cwd=tmp_path, env={"CELLGUARD_CACHE": str(tmp_path / "cache")})
    assert out.returncode == 0, out.stderr
    assert sorted(p.name for p in (tmp_path / "cache").rglob("*.stl")) == ["gripper.stl", "welding_torch.stl"]


DROP = object()


def rewrite(src, dst, change, summary=None):
    """Copy a trace record by record, letting ``change(topic, data)`` return replacement bytes, DROP, or None (keep);
    ``summary`` updates the recorder's summary metadata."""
    info = read_info(src)
    with open(dst, "wb") as f:
        w = Writer(f)
        w.start(profile=info.profile, library=info.library)
        schema_ids, channel_ids = {}, {}
        for a in info.attachments:
            w.add_attachment(create_time=a.create_time, log_time=a.log_time, name=a.name, media_type=a.media_type, data=a.data)
        for name, md in info.metadata.items():
            w.add_metadata(name, {**md, **summary} if summary and name == META_SUMMARY else md)
        for schema, ch, m in read_messages(src):
            sid = 0
            if schema is not None:
                if schema.id not in schema_ids:
                    schema_ids[schema.id] = w.register_schema(schema.name, schema.encoding, schema.data)
                sid = schema_ids[schema.id]
            if ch.id not in channel_ids:
                channel_ids[ch.id] = w.register_channel(ch.topic, ch.message_encoding, sid, ch.metadata)
            data = change(ch.topic, m.data)
            if data is DROP:
                continue
            data = data or m.data
            w.add_message(channel_ids[ch.id], m.log_time, data, m.publish_time, m.sequence)
        w.finish()


def faster_once(target: dict):
    """A ``rewrite`` change: the first warning-zone override made 0.05 faster (a decision that would have let the robot
    go faster); ``target`` gets its topic and cycle."""

    def bump(topic, data):
        if target or not topic.endswith("/override"):
            return None
        d = json.loads(data)
        if d["hold"] or d["reason"] == "deadline" or d["value"] >= 0.9:
            return None
        target.update(topic=topic, cycle=d["cycle"])
        d["value"] = round(d["value"] + 0.05, 6)
        return json.dumps(d, separators=(",", ":")).encode()

    return bump


def test_a_tampered_override_fails_naming_key_and_cycle(trace, tmp_path):
    target = {}
    bad = tmp_path / "tampered.mcap"
    rewrite(trace, bad, faster_once(target))
    assert target, "the trace has a warning-zone override to tamper with"
    out = check(bad)
    assert out.returncode == 1
    assert f"difference on {target['topic']} at cycle {target['cycle']}" in out.stderr, out.stderr
    assert "value" in out.stderr


def test_what_the_recorder_lost_is_said_beside_the_result_and_beside_a_difference(trace, tmp_path):
    assert read_info(trace).metadata[META_SUMMARY]["lost"] == "0"
    lost = tmp_path / "lost.mcap"
    rewrite(trace, lost, lambda topic, data: None, summary={"lost": "2"})
    out = check(lost)
    assert out.returncode == 0 and "(the recorder lost 2 sample(s) beyond recovery: the trace lacks them)" in out.stdout, out
    target = {}
    bad = tmp_path / "lost-and-tampered.mcap"
    rewrite(trace, bad, faster_once(target), summary={"lost": "1"})
    out = check(bad)
    assert out.returncode == 1 and f"difference on {target['topic']} at cycle {target['cycle']}" in out.stderr, out.stderr
    assert "(the recorder lost 1 sample(s) beyond recovery: the trace lacks them; a difference may be one of them missing)" in out.stderr


def test_a_tampered_distance_fails(trace, tmp_path):
    # Not the first report: its inputs may have been published before the recorder joined, and a report
    # the trace cannot reproduce is counted as not checkable rather than compared.
    target, seen = {}, [0]

    def shift(topic, data):
        if target or "/distance/" not in topic:
            return None
        seen[0] += 1
        if seen[0] < 200:
            return None
        d = json.loads(data)
        target.update(topic=topic, cycle=d["cycle"])
        d["distance"] += 1e-6
        return json.dumps(d, separators=(",", ":")).encode()

    bad = tmp_path / "tampered-distance.mcap"
    rewrite(trace, bad, shift)
    assert target, "the trace has 200 distance reports"
    out = check(bad)
    assert out.returncode == 1 and f"{target['topic']} at cycle {target['cycle']}" in out.stderr, out.stderr


def _without_the_start_up_holds(bump=0.0):
    """A rewrite that drops each robot's deadline HOLDs made before its first Closest (as a recorder that joined a
    moment after them has not got them), and adds ``bump`` to the value of ur5's first decision on a Closest."""
    seen = {"dropped": 0, "first": {}}

    def change(topic, data):
        if not topic.endswith("/override"):
            return None
        d = json.loads(data)
        if d["robot"] in seen["first"]:
            return None
        if d["reason"] == "deadline":
            seen["dropped"] += 1
            return DROP
        seen["first"][d["robot"]] = d
        if bump and d["robot"] == "ur5":
            d["value"] = round(d["value"] + bump, 6)
            return json.dumps(d, separators=(",", ":")).encode()
        return None

    return change, seen


def test_a_recording_begun_after_the_start_up_holds_checks_equal_and_says_so(trace, tmp_path):
    """The decider holds each robot it has not heard from one deadline after it starts: a recorder that joined later
    has not got those HOLDs, and a robot's first decision (a release from them) is not what a decider that never held
    it makes. The check makes it from the state the HOLD leaves, and says so; untouched, it says nothing of it."""
    out = check(trace)
    assert out.returncode == 0 and "held for the start-up deadline" not in out.stdout, out.stdout + out.stderr
    change, seen = _without_the_start_up_holds()
    late = tmp_path / "joined-late.mcap"
    rewrite(trace, late, change)
    # the run did hold both robots at start-up, and released them at 10 %
    assert seen["dropped"] > 0 and {r: d["value"] for r, d in seen["first"].items()} == {"ur5": 0.1, "ur10": 0.1}, seen
    out = check(late)
    assert out.returncode == 0, out.stderr
    assert "ur10, ur5: held for the start-up deadline before the recording began" in out.stdout, out.stdout


def test_a_tampered_first_decision_after_the_start_up_holds_still_fails(trace, tmp_path):
    # neither start-up state (never held, held for the deadline) reproduces a first decision made faster
    change, seen = _without_the_start_up_holds(bump=0.02)
    bad = tmp_path / "joined-late-tampered.mcap"
    rewrite(trace, bad, change)
    out = check(bad)
    assert out.returncode == 1, out.stdout
    assert f"difference on cellguard/two_arm/robot/ur5/override at cycle {seen['first']['ur5']['cycle']}" in out.stderr, out.stderr


def test_check_of_a_file_that_is_not_a_trace(tmp_path):
    p = tmp_path / "junk.mcap"
    p.write_bytes(b"not an mcap file at all")
    out = check(p)
    assert out.returncode == 2 and "error" in out.stderr


def test_trace_latency_bench_reads_every_hop_of_a_real_run(trace):
    """`cellguard bench --trace TRACE` (per-hop latency of a recorded run) on the recorded run."""
    out = cellguard("bench", "--trace", trace)
    assert out.returncode == 0, out.stderr[-2000:]
    lines = out.stdout.splitlines()
    for robot in ("ur5", "ur10"):
        for a, b in (("joints", "distance"), ("distance", "override"), ("distance", "closest"), ("joints", "override")):
            row = [ln for ln in lines if ln.split()[:4] == [robot, a, "->", b]]
            assert row, (robot, a, b, out.stdout)
            median = float(row[0].split("median")[1].split("ms")[0])
            assert 0.0 < median < 1000.0


def test_a_cycle_whose_joints_were_not_recorded_leaves_the_next_cycles_checkable(trace, tmp_path):
    """Without one cycle's joints (its CellJoints lost) that cycle's Closest cannot be recomputed; the next one's
    acceleration is still checked, against the recorded Closest before it."""
    dropped = {}

    def drop(topic, data):
        if dropped or topic != "cellguard/two_arm/joints":
            return None
        d = json.loads(data)
        if d["cycle"] < 150:
            return None
        dropped["cycle"] = d["cycle"]
        return DROP

    gap = tmp_path / "gap.mcap"
    rewrite(trace, gap, drop)
    assert dropped
    out = check(gap)
    assert out.returncode == 0, out.stderr
    assert "recomputed and equal" in out.stdout

    target = {}

    def accel(topic, data):
        if target or not topic.endswith("/ur10/closest"):
            return None
        d = json.loads(data)
        if d["cycle"] <= dropped["cycle"] + 1 or not d["complete"]:
            return None
        target.update(cycle=d["cycle"])
        d["link_accel"] += 0.5
        return json.dumps(d, separators=(",", ":")).encode()

    bad = tmp_path / "gap-accel.mcap"
    rewrite(gap, bad, accel)
    out = check(bad)
    assert out.returncode == 1 and f"at cycle {target['cycle']}" in out.stderr and "link_accel" in out.stderr, out.stderr



def test_an_undecodable_record_is_counted_and_fails_the_check(trace, tmp_path):
    """A record on a message key that does not decode is checked by nothing: the check says how many and fails."""
    hit = {}

    def garble(topic, data):
        if hit or topic != "cellguard/two_arm/joints":
            return None
        d = json.loads(data)
        if d["cycle"] < 100:
            return None
        hit.update(topic=topic, cycle=d["cycle"])
        return b'{"cell":"two_arm","robot":"ur5"}'  # no CellJoints

    bad = tmp_path / "undecodable.mcap"
    rewrite(trace, bad, garble)
    assert hit
    out = check(bad)
    assert out.returncode == 2, out.stdout + out.stderr
    assert "undecodable records on message keys: 1 (1 joints)" in out.stderr and hit["topic"] in out.stderr, out.stderr
    assert "recomputed and equal" in out.stderr  # the rest was checked all the same


def test_the_check_counts_each_undecodable_record_by_kind(tmp_path):
    from protocol import keys
    from protocol.messages import encode
    from services.common.cell import load_cell
    from services.replay.check import CheckResult, Undecodable, _load, check as check_trace
    from test_recorder import CELL, MS, T0, cell_joints, write_trace

    good = [(keys.joints(CELL), encode(cell_joints(c, T0 + c * 4 * MS)), T0 + c * 4 * MS) for c in range(3)]
    bad = [(keys.joints(CELL), b"{not json", T0 + 20 * MS),
           (keys.override(CELL, "ur10"), b'{"cell":"two_arm"}', T0 + 21 * MS),
           (keys.joints(CELL), b"[]", T0 + 22 * MS),
           ("cellguard/two_arm/no/such/key", b"anything", T0 + 23 * MS)]  # no message key: not the check's to decode
    path = tmp_path / "t.mcap"
    write_trace(path, good, extra=bad, cell=load_cell(TWO_ARM))
    res = CheckResult()
    assert len(_load(str(path), res)) == 3
    assert dict(res.undecodable) == {"joints": 2, "override": 1}
    assert res.first_undecodable.startswith(f"on {keys.joints(CELL)} at log time {T0 + 20 * MS}:")
    with pytest.raises(Undecodable) as exc:
        check_trace(str(path))
    assert sum(exc.value.result.undecodable.values()) == 3 and "undecodable records on message keys: 3 (2 joints, 1 override)" in str(exc.value)
