"""The protocol (:mod:`swarm.protocol`): keys, schemas, the codec, the grants, and
that the code uses nothing it does not declare — statically (no key written out
anywhere else) and dynamically (every key and payload of an in-memory run with
faults, checked against the declarations and the grants of the role that sent it).
"""

from __future__ import annotations

import ast
import math
import threading
import warnings
from pathlib import Path

import msgpack
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from swarm import scenario
from swarm.protocol import VERSION, Codec, encode, keys
from swarm.protocol.grants import CAPABILITIES, allowed, grants, includes
from swarm.protocol.keys import AGENT, INJECTOR, KEYS, MONITOR, PUT, QUERY, ROLES, TOKEN, VIEWER, WORLD
from swarm.protocol.schemas import FAULT_LOG_MAX, SCHEMAS, SEQ_MAX
from swarm.transport.memory import MemoryBus

ROOT = Path(__file__).resolve().parents[1]


def _load(name, sets=()):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return scenario.load(name, list(sets))


# --------------------------------------------------------------------------- keys


def test_builders_patterns_and_parse():
    assert (keys.event(3), keys.cmd(0), keys.sense(12), keys.ready(1), keys.stats(5), keys.alive(2)) == (
        "event/3", "cmd/0", "sense/12", "ready/1", "stats/5", "alive/2")
    assert (keys.EVENT_ANY, keys.ALIVE_ANY, keys.CLOCK, keys.ALIVE_WORLD) == ("event/*", "alive/*", "clock",
                                                                             "alive/world")
    assert keys.parse("cmd/3") == ("cmd", 3) and keys.parse("clock") == ("clock", None)
    assert keys.parse("alive/world") == ("alive_world", None) and keys.parse("alive/0") == ("alive", 0)
    assert keys.parse("faults/tick") == ("faults_tick", None)
    for bad in ("cmd/abc", "ready/-1", "cmd/03", "cmd/", "cmd", "cmd/1/2", "clock/1", "event/*", "x/1",
                "cmd/٣", "cmd/+1", "cmd/ 1", "", "alive/worlds"):
        assert keys.parse(bad) is None, bad
    assert keys.parse("cmd/6", n=6) is None and keys.parse("cmd/5", n=6) == ("cmd", 5)
    assert Codec(6, 2).index("cmd/5", "cmd") == 5 and Codec(6, 2).index("cmd/5", "ready") is None
    for bad in (-1, True, 1.0, "1"):
        with pytest.raises(ValueError):
            keys.event(bad)
    assert keys.declared("event/*") is KEYS["event"] and keys.declared("event/7") is KEYS["event"]
    assert keys.declared("events/*") is None and keys.declared("**") is None


def test_every_key_names_declared_schemas_and_roles():
    for spec in KEYS.values():
        assert spec.interaction in (PUT, QUERY, TOKEN)
        assert (spec.schema is None) == (spec.interaction == TOKEN), spec.name
        assert (spec.reply is not None) == (spec.interaction == QUERY), spec.name
        for kind in (spec.schema, spec.reply):
            assert kind is None or kind in SCHEMAS, (spec.name, kind)
        assert spec.writers and spec.readers and (spec.writers | spec.readers) <= set(ROLES)
        assert keys.parse(spec.key(0) if spec.indexed else spec.pattern) == (spec.name, 0 if spec.indexed else None)
    used = {k for s in KEYS.values() for k in (s.schema, s.reply) if k}
    assert used == set(SCHEMAS), "a schema no key carries"


# --------------------------------------------------------------------------- codec

TEL = {"flag": False, "x": 0.5, "v": [1.0, 2.0], "n": 3}      # a controller's names: not the protocol's
CMD = dict(i=1, k=2, u=[0.1, 1.0], cmd=[0.0, 0.0], tel=TEL, period_s=0.0, seq=0)


def test_encode_refuses_undeclared_and_missing_fields():
    encode("cmd", **CMD)
    encode("cmd", **CMD, dropout=True)            # optional
    with pytest.raises(ValueError, match="lacks fields"):
        encode("event", i=1, seq=2)
    with pytest.raises(ValueError, match="undeclared fields"):
        encode("event", i=1, seq=2, k=3, extra=4)
    with pytest.raises(ValueError, match="not a message type"):
        encode("nope", i=1)


def _raw(kind, **fields):
    return msgpack.packb({"v": VERSION, "type": kind, **fields})


def test_decoder_checks_types_ranges_and_fields_and_counts_each_reason():
    dec = Codec(6, 2, pose_width=3, ticks=100).decoder("t")
    assert dec.decode("cmd", encode("cmd", **CMD), "cmd/1", sender=1)["u"] == [0.1, 1.0]
    bad = {
        "field:k": [dict(CMD, k=-1), dict(CMD, k=101), dict(CMD, k=True), dict(CMD, k=3.0)],
        "field:i": [dict(CMD, i=6), dict(CMD, i=-1)],
        "field:u": [dict(CMD, u=[0.1]), dict(CMD, u=[math.nan, 0.0]), dict(CMD, u=[math.inf, 0.0]),
                    dict(CMD, u=[1e9, 0.0]), dict(CMD, u=[True, 0.0]), dict(CMD, u="xx")],
        "field:cmd": [dict(CMD, cmd=[0.0, 0.0, 0.0])],
        "field:tel": [dict(CMD, tel=None), dict(CMD, tel=[1.0]), {k: v for k, v in CMD.items() if k != "tel"}],
        "field:period_s": [dict(CMD, period_s=-0.1)],
        "field:undeclared": [dict(CMD, extra=1)],
    }
    for reason, cases in bad.items():
        for m in cases:
            assert dec.decode("cmd", _raw("cmd", **m), "cmd/1", sender=1) is None, (reason, m)
        assert dec.rejected[reason] == len(cases), reason
    ints = dec.decode("cmd", _raw("cmd", **dict(CMD, u=[1, 0])), "cmd/1", sender=1)
    assert ints["u"] == [1.0, 0.0] and all(type(v) is float for v in ints["u"])     # integers are numbers
    assert dec.decode("event", _raw("event", i=1, seq=SEQ_MAX + 1, k=0), "event/1") is None
    assert dec.decode("event", _raw("event", i=1, seq=2**64 - 1, k=-2**63), "event/1") is None
    assert dec.decode("event", _raw("event", i=1, seq=3, k=5), "event/2", sender=2) is None
    assert dec.rejected["sender"] == 1
    assert dec.decode("clock", _raw("clock", k=1, t=0.1, phase=1, seqs=[0] * 5, end=False), "clock") is None
    assert dec.decode("clock", _raw("clock", k=1, t=0.1, phase=3, seqs=[0] * 6, end=False), "clock") is None
    assert dec.decode("sense_q", _raw("sense_q", i=0, k=-1, nbrs=[1, 2]), "sense/0") is not None   # realtime
    for nbrs in ([1, 1], [6], [-1], [True], [1.0]):
        assert dec.decode("sense_q", _raw("sense_q", i=0, k=0, nbrs=nbrs), "sense/0") is None, nbrs
    ok = dec.decode("state", _raw("state", k=1, t=0.05, n=6, pose=[0.5] * 18), "state")
    assert ok is not None and dec.decode("state", _raw("state", k=1, t=0.05, n=6, pose=[0.5] * 12), "state") is None
    d = dec.to_dict()
    assert d["accepted"] == 4 and d["rejected"] == sum(dec.rejected.values())


def test_telemetry_is_a_bounded_map_of_numbers_bools_and_vectors():
    """The cmd's ``tel``: any names (the world checks them against the controller's spec),
    values a bool, an int, a float (±inf and NaN too: a value the controller has not) or
    D finite numbers (as floats); bounded in items, name length and magnitude."""
    dec = Codec(6, 2).decoder("t")

    def tel(t):
        m = dec.decode("cmd", _raw("cmd", **dict(CMD, tel=t)), "cmd/1", sender=1)
        return None if m is None else m["tel"]
    assert tel(TEL) == TEL and tel({}) == {}
    odd = tel({"inf": math.inf, "ninf": -math.inf, "nan": math.nan, "big": 1e14, "v": [1, 2], "neg": -4})
    assert odd["inf"] == math.inf and odd["ninf"] == -math.inf and math.isnan(odd["nan"])
    assert odd["v"] == [1.0, 2.0] and all(type(c) is float for c in odd["v"]) and odd["neg"] == -4
    assert msgpack.unpackb(encode("cmd", **dict(CMD, tel={"thr": math.inf})))["tel"]["thr"] == math.inf
    for bad in ({"x": 1e16}, {"x": -1e16}, {"v": [1.0]}, {"v": [1.0, 2.0, 3.0]}, {"v": [math.nan, 0.0]},
                {"v": [math.inf, 0.0]}, {"v": [True, 0.0]}, {"x": None}, {"x": "s"}, {"x": {"y": 1}},
                {"x": 2**60}, {"x" * 33: 1.0}, {str(j): 0.0 for j in range(65)}):
        assert tel(bad) is None, bad
    assert dec.decode("cmd", _raw("cmd", **dict(CMD, tel={1: 0.0})), "cmd/1", sender=1) is None   # a key not a name
    assert dec.rejected["field:tel"] + dec.rejected["malformed"] == 14


def test_decoder_type_tables_reject_bools_floats_and_missing():
    d = Codec(6, 2).decoder("t")
    assert d.decode("ready", encode("ready", i=1, k=3, triggered=True, seq=2), "ready/1", sender=1) is not None
    for bad in ({"k": True}, {"k": 3.0}, {"seq": None}, {"triggered": 1}):
        m = {"v": VERSION, "type": "ready", "i": 1, "k": 3, "triggered": True, "seq": 2, **bad}
        assert d.decode("ready", msgpack.packb(m), "ready/1", sender=1) is None
    m = {"v": VERSION, "type": "ready", "i": 1, "k": 3, "triggered": True}
    assert d.decode("ready", msgpack.packb(m), "ready/1", sender=1) is None
    assert d.rejected["field:seq"] == 2 and d.rejected["field:k"] == 2
    for raw in (b"\xc1\xff", msgpack.packb([1]), msgpack.packb({"v": 2, "type": "ready"}),
                msgpack.packb({"v": True, "type": "ready"}), msgpack.packb({"v": 1, "type": "event"})):
        assert d.decode("ready", raw, "ready/1") is None
    assert {"malformed", "not-a-map", "version", "type"} <= set(d.rejected)


def test_sense_rows_nullable_bounded_and_floats():
    dec = Codec(6, 3).decoder("t")
    rows = [[0.1 * j, 0.2, -0.3] for j in range(5)]
    m = dec.decode("sense", encode("sense", i=0, k=1, p=[0.1, 0.2, 0.3], theta=0.0, r=rows), "sense/0", 0)
    assert m["r"] == rows
    assert dec.decode("sense", encode("sense", i=0, k=1, p=[0.0] * 3, theta=0.0, r=[None] + rows[1:]),
                      "sense/0", 0)["r"][0] is None
    m = dec.decode("sense", encode("sense", i=0, k=1, p=[0, 1, 2], theta=0, r=[[1, 0, 2]]), "sense/0", 0)
    assert m["p"] == [0.0, 1.0, 2.0] and m["r"] == [[1.0, 0.0, 2.0]] and type(m["r"][0][0]) is float
    for bad_row in ([0.1, True, 0.3], [0.1, 0.2], [0.1, math.nan, 0.2], [math.inf, 0.0, 0.2], "x",
                    [0.1, None, 0.2]):
        assert dec.decode("sense", encode("sense", i=0, k=1, p=[0.0] * 3, theta=0.0, r=[bad_row] + rows[1:]),
                          "sense/0", 0) is None, bad_row
    assert dec.decode("sense", encode("sense", i=0, k=1, p=[0.0] * 3, theta=0.0, r=rows * 2), "sense/0", 0) is None


def test_agent_keeps_last_seen_rows_of_a_neighbour_out_of_range():
    from agents.agent import Agent
    sc = _load("paper-sphere-200")
    ag = Agent(sc, 0, None)
    deg = len(ag.nbrs)
    rows = [[0.1 * j, 0.2, -0.3] for j in range(deg)]
    m = ag.dec.decode("sense", encode("sense", i=0, k=1, p=[0.1, 0.2, 0.3], theta=0.0, r=rows), "sense/0", 0)
    p, theta, r = ag._parse_sense(m)
    assert r == rows and p == [0.1, 0.2, 0.3]
    assert ag._parse_sense(dict(m, r=rows[1:])) is None and ag.dec.rejected["shape"] == 1   # one row short
    out = ag._parse_sense(dict(m, r=[None] + rows[1:]))
    assert out is not None and out[2][0] == rows[0] and ag.stats.out_of_range == 1


_cell = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-2 ** 63, 2 ** 64 - 1),
                  st.booleans(), st.none(), st.text(max_size=2), st.just([1.0]))


def _rows_plain(rows, width, max_len, mag):
    if type(rows) is not list or len(rows) > max_len:
        return None
    out = []
    for row in rows:
        if row is None:
            out.append(None)
            continue
        if type(row) is not list or len(row) != width or not all(type(v) in (int, float) for v in row):
            return None
        row = [float(v) for v in row]
        if not all(math.isfinite(v) and abs(v) <= mag for v in row):
            return None
        out.append(row)
    return out


@settings(max_examples=300, deadline=None)
@given(rows=st.one_of(st.lists(st.one_of(st.none(), st.lists(_cell, max_size=4)), max_size=7),
                      st.lists(st.lists(st.floats(-5, 5), min_size=3, max_size=3), max_size=7),
                      st.none(), st.text(max_size=3)))
def test_rows_checker_accepts_and_rejects_exactly_what_the_plain_check_does(rows):
    from swarm.protocol.schemas import BAD, Dims, Rows
    check = Rows("N", "D", 1e6, nullable=True).compile(Dims(n=6, dim=3, pose_width=3))
    got = check(rows)
    want = _rows_plain(rows, 3, 6, 1e6)
    assert (None if got is BAD else got) == want


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=64) | st.builds(lambda d: msgpack.packb(d), st.dictionaries(
    st.sampled_from(["v", "type", "i", "k", "seq", "x", "nbrs"]),
    st.one_of(st.integers(-2**63, 2**64 - 1), st.floats(), st.booleans(), st.none(), st.text(max_size=4),
              st.lists(st.integers(-3, 9), max_size=8)), max_size=7)))
def test_decoding_never_raises(payload):
    dec = Codec(6, 2).decoder("fuzz")
    for kind in SCHEMAS:
        dec.decode(kind, payload, "k")
    assert dec.accepted + sum(dec.rejected.values()) == len(SCHEMAS)


def test_encode_from_many_threads_gives_packb_bytes():
    out: dict[int, list[bytes]] = {}

    def work(t):
        out[t] = [encode("event", i=t, seq=s, k=s + t) for s in range(2000)]

    threads = [threading.Thread(target=work, args=(t,)) for t in range(4)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    for t, payloads in out.items():
        assert payloads == [msgpack.packb({"v": VERSION, "type": "event", "i": t, "seq": s, "k": s + t},
                                          use_bin_type=True) for s in range(2000)]


# --------------------------------------------------------------------------- grants


def test_grants_follow_the_key_table():
    assert grants(AGENT, 3) == {"put": ("cmd/3", "event/3", "ready/3", "stats/3"), "subscribe": ("clock", "event/*"),
                                "query": ("sense/3",), "token": ("alive/3",), "watch": ("alive/*",)}
    assert grants(WORLD)["subscribe"] == ("clock", "cmd/*", "event/*", "ready/*", "stats/*")   # (its own clock too)
    assert grants(WORLD)["reply"] == ("sense/*",) and grants(INJECTOR) == {"reply": ("faults/tick",)}
    assert grants(MONITOR) == {"subscribe": ("state",)}
    for role in ROLES:
        g = grants(role, 0)
        for spec in KEYS.values():
            write, read = {PUT: ("put", "subscribe"), QUERY: ("query", "reply"),
                           TOKEN: ("token", "watch")}[spec.interaction]
            key = spec.key(0) if spec.indexed else spec.pattern
            assert allowed(role, write, key, 0) == (role in spec.writers), (role, spec.name)
            assert allowed(role, read, spec.wildcard, 0) == (role in spec.readers), (role, spec.name)
        assert set(g) <= set(CAPABILITIES)
    assert not allowed(AGENT, "put", "cmd/4", 3) and allowed(AGENT, "subscribe", "event/4", 3)
    assert not allowed(VIEWER, "subscribe", "**".replace("**", "cmd/*"))
    assert includes("alive/*", "alive/world") and not includes("alive/world", "alive/*")


def test_acl_is_the_grants_of_each_usernames_roles():
    from swarm.deploy import acl
    a = acl.acl_config("r", 3)
    rules = {r["id"]: r for r in a["rules"]}
    held: dict[str, set[tuple[str, str]]] = {}
    for pol in a["policies"]:
        for rid in pol["rules"]:
            r = rules[rid]
            if (r["flows"], r["messages"][0]) in ((["ingress"], "put"), (["ingress"], "declare_subscriber"),
                                                  (["ingress"], "query"), (["ingress"], "declare_queryable"),
                                                  (["ingress"], "liveliness_token"),
                                                  (["ingress"], "declare_liveliness_subscriber")):
                cap = {"put": "put", "declare_subscriber": "subscribe", "query": "query",
                       "declare_queryable": "reply", "liveliness_token": "token",
                       "declare_liveliness_subscriber": "watch"}[r["messages"][0]]
                for s in pol["subjects"]:
                    held.setdefault(s, set()).update((cap, k[len("swarm/r/"):]) for k in r["key_exprs"])
    expect = {"world": grants(WORLD), "viewer": {**grants(MONITOR), **grants(VIEWER)},
              **{f"agent-{i}": grants(AGENT, i) for i in range(3)}}
    expect["viewer"]["subscribe"] = tuple(sorted(set(grants(MONITOR)["subscribe"]) | set(grants(VIEWER)["subscribe"])))
    for user, g in expect.items():
        assert held[user] == {(c, k) for c, ks in g.items() for k in ks}, user


# --------------------------------------------------------------------------- the code uses only what is declared

#: Heads of the keys with an agent id (``event/3``) and the keys without (``alive/world``).
_HEADS = tuple(sorted({s.pattern.split("/", 1)[0] + "/" for s in KEYS.values() if "/" in s.pattern}))
_WHOLE = {s.pattern for s in KEYS.values() if "/" not in s.pattern}     # clock, state
_TRANSPORT_CALLS = {"put", "subscribe", "subscribe_pull", "queryable", "liveliness_token", "watch_liveliness",
                    "wait_for_subscribers", "has_subscribers"}
SCANNED = ("swarm", "agents", "world", "viz", "bench")


def _docstrings(tree: ast.AST) -> set[int]:
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)) and node.body:
            first = node.body[0]
            if isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant):
                out.add(id(first.value))
    return out


def key_literals(text: str) -> list[tuple[int, str]]:
    """(line, literal) of every key written out: a string or f-string starting with a key's
    head (``"event/"``, ``f"cmd/{i}"``, ``"alive/world"``), or ``"clock"``/``"state"`` as
    the key of a transport call or of a decoder's ``decode``/``reject`` (docstrings aside)."""
    tree = ast.parse(text)
    skip = _docstrings(tree) | {id(v) for n in ast.walk(tree) if isinstance(n, ast.JoinedStr) for v in n.values}
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Constant) and isinstance(node.value, str) and id(node) not in skip:
            if node.value.startswith(_HEADS):
                out.append((node.lineno, node.value))
        elif isinstance(node, ast.JoinedStr) and node.values and isinstance(node.values[0], ast.Constant):
            head = str(node.values[0].value)
            if head.startswith(_HEADS):
                out.append((node.lineno, ast.unparse(node)))
        elif isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute):
            name = node.func.attr
            args = list(node.args)
            if name in _TRANSPORT_CALLS or (name == "get" and any(k.arg == "timeout_s" for k in node.keywords)):
                cands = args[:1]
            elif name == "decode":
                cands = args[2:3]
            elif name == "reject":
                cands = args[:1]
            else:
                continue
            out += [(node.lineno, c.value) for c in cands
                    if isinstance(c, ast.Constant) and c.value in _WHOLE]
    return out


def test_key_literal_finder_catches_every_form():
    text = ('"""Docs may say ``event/<i>`` and "clock"."""\n'
            't.put("clock", b"")\nt.subscribe(f"event/{j}", cb)\nx = "ready/*"\n'
            't.get("sense/3", q, timeout_s=1)\nd.decode("state", p, "state")\nd.reject("clock", "x")\n'
            't.liveliness_token("alive/world")\nrec["cmd"]\ns.get("state")\nname = f"agent-{i}"\n'
            'h = "faults/tick"\n')
    found = sorted(key_literals(text))
    assert found == [(2, "clock"), (3, "f'event/{j}'"), (4, "ready/*"), (5, "sense/3"), (6, "state"), (7, "clock"),
                     (8, "alive/world"), (12, "faults/tick")], found


def test_no_key_is_written_out_beside_the_protocol():
    found = []
    for d in SCANNED:
        for path in sorted((ROOT / d).rglob("*.py")):
            rel = path.relative_to(ROOT)
            if rel.parts[:2] == ("swarm", "protocol") or "__pycache__" in rel.parts:
                continue
            found += [f"{rel}:{line}: {lit}" for line, lit in key_literals(path.read_text())]
    assert not found, "keys written out instead of built with swarm.protocol.keys:\n" + "\n".join(found)


_FORBIDDEN_TIME = ("time.monotonic", "time.sleep", "time.perf_counter", "time.time")
_TIMED = ("agents", "world", "swarm/faults", "swarm/app/injector.py")


def test_time_only_through_an_injected_clock():
    found = []
    for d in _TIMED:
        root = ROOT / d
        for path in sorted([root] if root.is_file() else root.rglob("*.py")):
            tree = ast.parse(path.read_text())
            for node in ast.walk(tree):
                if isinstance(node, ast.Attribute) and ast.unparse(node) in _FORBIDDEN_TIME:
                    found.append(f"{path.relative_to(ROOT)}:{node.lineno}: {ast.unparse(node)}")
                if isinstance(node, ast.ImportFrom) and node.module == "time":
                    found.append(f"{path.relative_to(ROOT)}:{node.lineno}: from time import ...")
    assert not found, "time read or slept outside swarm.clock:\n" + "\n".join(found)


class RecordingTransport:
    """A transport that records every key and payload one process (``role``, agent ``i``)
    sends, declares or answers with."""

    def __init__(self, inner, role: str, i: int | None, log: list):
        self.inner, self.role, self.i, self.log = inner, role, i, log
        self.run = inner.run

    def _rec(self, op, key, payload=None):
        self.log.append((self.role, self.i, op, key, payload))

    def put(self, key, payload):
        self._rec("put", key, payload)
        self.inner.put(key, payload)

    def subscribe(self, key_expr, callback, **kw):
        self._rec("subscribe", key_expr)
        return self.inner.subscribe(key_expr, callback, **kw)

    def subscribe_pull(self, key_expr, capacity=1024):
        self._rec("subscribe", key_expr)
        return self.inner.subscribe_pull(key_expr, capacity)

    def queryable(self, key_expr, handler):
        self._rec("reply", key_expr)

        def answer(key, payload):
            reply = handler(key, payload)
            if reply is not None:
                self._rec("reply-payload", key, reply)
            return reply
        return self.inner.queryable(key_expr, answer)

    def get(self, key, payload=b"", timeout_s=1.0):
        self._rec("query", key, payload)
        return self.inner.get(key, payload, timeout_s)

    def liveliness_token(self, key):
        self._rec("token", key)
        return self.inner.liveliness_token(key)

    def watch_liveliness(self, key_expr, callback, history=True):
        self._rec("watch", key_expr)
        return self.inner.watch_liveliness(key_expr, callback, history)

    def close(self):
        self.inner.close()


def _check_log(sc, log) -> set[str]:
    """Assert every record is declared, granted to its role and decodes; returns the key names used."""
    dec = Codec.for_scenario(sc).decoder("check")
    used, problems = set(), []
    for role, i, op, key, payload in log:
        spec = keys.declared(key)
        if spec is None:
            problems.append(f"{role} {i}: {op} on undeclared key {key!r}")
            continue
        used.add(spec.name)
        capability = "reply" if op == "reply-payload" else op
        if not allowed(role, capability, key, i):
            problems.append(f"{role} {i}: may not {capability} {key!r}")
        kind = {"put": spec.schema, "query": spec.schema, "reply-payload": spec.reply}.get(op)
        if kind is not None and dec.decode(kind, payload, key) is None:
            problems.append(f"{role} {i}: {op} on {key!r}: not a valid {kind} message "
                            f"({dict(dec.rejected)}): {msgpack.unpackb(payload)!r:.200}")
            dec.rejected.clear()
    assert not problems, "\n".join(problems[:20])
    return used


def test_an_in_memory_run_with_faults_uses_only_declared_keys_and_fields(tmp_path):
    """World, agents, a client following the state stream and the process-fault injector through
    recording transports: every key matches a declaration, is granted to the role that
    uses it, and every payload decodes against its schema with only declared fields."""
    from swarm.app.injector import ProcessInjector
    from swarm.faults import wiring
    from test_fault_runs import run_faulty_in_memory
    from world.process_faults import world_process_hook
    sc = _load("paper-complete", ["ticks=40"])
    plan = wiring.load_plan(sc, None, ["drop event 0.3", "delay event 1-2", "duplicate event 0.3",
                                       "delay sense 1", "drop cmd 0.2", "range 1.2", "freeze 2 at 10 for 4"])
    log: list = []
    bus = MemoryBus()
    states: list = []
    RecordingTransport(bus.transport("f"), MONITOR, None, log).subscribe(keys.STATE, lambda k, p: states.append(p))
    injector = ProcessInjector(plan, RecordingTransport(bus.transport("f"), INJECTOR, None, log), {}, spawn=None,
                               codec=Codec.for_scenario(sc))

    def hooks(world_transport):
        before_tick, frozen = world_process_hook(plan, world_transport, timeout_s=2.0)
        return {"before_tick": before_tick, "frozen": frozen}
    s, arr, counters, agents = run_faulty_in_memory(
        sc, plan, tmp_path, transport=lambda role, i, t: RecordingTransport(t, role, i, log), world_hooks=hooks,
        bus=bus)
    assert s["complete"] and len(states) == sc.ticks and [d["action"] for d in injector.log] == ["frozen", "resumed"]
    used = _check_log(sc, log)
    assert used == set(KEYS), f"keys the run never used: {set(KEYS) - used}"
    assert s["messages"]["rejected"] == 0
    assert all(r["messages"]["rejected"] == 0 for r in s["agent_reports"].values())
    reports = s["agent_reports"]
    assert len(reports) == sc.n and s["faults"]["event"]["dropped"] > 0
    assert 0 < len(s["fault_log"]["entries"]) <= min(s["fault_log"]["reported"], 2000)
    assert s["fault_log"]["reported"] <= sc.n * FAULT_LOG_MAX + 1000          # each agent sends its newest
