"""Tests of the fault plan (swarm.faults) and its injector (swarm.faults.layer)."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import threading
import time
import tomllib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from swarm.faults import (CLEAN, WORLD, Decision, FaultPlan, FaultPlanError, MessageFault, Partition,
                          ProcessFault, SensorFault, arrival_tick, check_agents, decide,
                          parse_fault_shorthand, plan_from_dict, plan_from_shorthand, plan_to_dict,
                          process_actions_at, process_resumes_at, range_mask, sense_noise,
                          sense_range_m)
from swarm.faults.layer import FaultCounters, FaultyTransport, default_channel_of
from swarm.transport.base import Transport

ROOT = Path(__file__).resolve().parents[1]


# =========================================================================== plan data and parsing

TOML = """
[faults]
seed = 7

[[faults.message]]
kind = "drop"
channel = "event"
p = 0.3
sender = 0
window = [100, 200]

[[faults.message]]
kind = "delay"
channel = "event"
delay_ticks = [5, 20]
delay_ms = 50.0

[[faults.message]]
kind = "duplicate"
channel = "cmd"
copies = 2

[[faults.message]]
kind = "reorder"
channel = "event"
p = 0.1

[[faults.message]]
kind = "drop"
channel = "sense"
p = 0.05
receiver = 3

[[faults.partition]]
groups = [[0, 1, 2], [3, 4, 5]]
window = [0, 500]

[[faults.process]]
kind = "kill"
agent = 2
at_tick = 300

[[faults.process]]
kind = "freeze"
agent = 1
at_tick = 10
duration_ticks = 50

[[faults.process]]
kind = "restart"
agent = 1
at_tick = 60

[[faults.sensor]]
kind = "noise_rel"
sigma = 0.01
agent = 1
window = [0, 1000]

[[faults.sensor]]
kind = "range"
range_m = 1.5
"""


def toml_plan() -> FaultPlan:
    return plan_from_dict(tomllib.loads(TOML)["faults"], n_agents=6)


def test_toml_layout_parses_to_the_documented_faults():
    plan = toml_plan()
    assert plan.seed == 7
    assert plan.message[0] == MessageFault("drop", "event", sender=0, p=0.3, window=(100, 200))
    assert plan.message[1] == MessageFault("delay", "event", delay_ticks=(5, 20), delay_ms=50.0)
    assert plan.message[1].p == 1.0
    assert plan.message[2].copies == 2
    assert (plan.message[3].delay_ticks, plan.message[3].delay_ms) == (1, 50.0)  # reorder defaults
    assert plan.partitions[0].groups == (frozenset({0, 1, 2}), frozenset({3, 4, 5}))
    assert [f.kind for f in plan.process] == ["kill", "freeze", "restart"]
    assert plan.sensor[1].range_m == 1.5
    assert not plan.is_empty


def test_dict_round_trip_through_json():
    plan = toml_plan()
    d = json.loads(json.dumps(plan_to_dict(plan)))
    assert plan_from_dict(d) == plan
    assert plan_to_dict(plan_from_dict(d)) == plan_to_dict(plan)


def test_seed_precedence_and_empty_plan():
    assert plan_from_dict({}, seed=3) == FaultPlan.empty(3)
    assert FaultPlan.empty().is_empty
    assert plan_from_dict({"seed": 9}, seed=3).seed == 9
    with pytest.raises(FaultPlanError, match=r"^faults.seed: no seed"):
        plan_from_dict({})


# --- hypothesis: any valid plan round-trips

_window = st.none() | st.tuples(st.integers(0, 1000), st.integers(1, 1000)).map(lambda t: (t[0], t[0] + t[1]))
_agent = st.integers(0, 7)
_ticks_range = st.tuples(st.integers(0, 9), st.integers(0, 9)).map(lambda t: tuple(sorted(t)))
_ms = st.floats(0, 500, allow_nan=False)
_ms_range = st.tuples(_ms, _ms).map(lambda t: tuple(sorted(t)))


@st.composite
def message_faults(draw):
    kind = draw(st.sampled_from(["drop", "delay", "duplicate", "reorder"]))
    channel = draw(st.sampled_from(["event", "cmd"] + (["sense"] if kind in ("drop", "delay") else [])))
    kw = {"window": draw(_window)}
    if channel != "sense":
        kw["sender"] = draw(st.none() | _agent)
    if channel != "cmd":
        kw["receiver"] = draw(st.none() | _agent)
    if kind == "drop" or draw(st.booleans()):
        kw["p"] = draw(st.floats(0, 1))
    if kind == "delay":
        kw["delay_ticks"] = draw(st.integers(0, 20) | _ticks_range)
        kw["delay_ms"] = draw(_ms | _ms_range)
    if kind == "reorder" and draw(st.booleans()):
        kw["delay_ticks"] = draw(st.integers(1, 5))
        kw["delay_ms"] = draw(st.floats(0.5, 100))
    if kind == "duplicate" and draw(st.booleans()):
        kw["copies"] = draw(st.integers(1, 4))
    return MessageFault(kind, channel, **kw)


_partitions = st.lists(st.integers(0, 7), min_size=2, max_size=8, unique=True).flatmap(
    lambda ids: st.tuples(st.integers(1, len(ids) - 1), _window).map(
        lambda t: Partition((ids[:t[0]], ids[t[0]:]), window=t[1])))
_process = st.builds(
    lambda kind, agent, at, dur: ProcessFault(kind, agent, at, dur if kind == "freeze" else None),
    st.sampled_from(["kill", "freeze", "restart"]), _agent, st.integers(0, 1000), st.none() | st.integers(1, 100))
_sensor = st.one_of(
    st.builds(SensorFault, st.sampled_from(["noise_rel", "noise_odom"]), st.none() | _agent,
              sigma=st.floats(1e-6, 1.0), window=_window),
    st.builds(SensorFault, st.just("range"), st.none() | _agent, range_m=st.floats(0.01, 10.0), window=_window))
_plans = st.builds(
    lambda seed, m, parts, procs, sens: FaultPlan(seed, tuple(m), tuple(parts), tuple(procs), tuple(sens)),
    st.integers(0, 2**64), st.lists(message_faults(), max_size=6), st.lists(_partitions, max_size=2),
    st.lists(_process, max_size=8, unique_by=lambda f: f.agent), st.lists(_sensor, max_size=3))


@given(_plans)
@settings(max_examples=200, deadline=None)
def test_any_plan_round_trips(plan):
    d = json.loads(json.dumps(plan_to_dict(plan)))
    assert plan_from_dict(d, n_agents=8) == plan


# --- shorthand

SHORTHAND = [
    ("drop event 0.3", MessageFault("drop", "event", p=0.3)),
    ("drop event 0.3 from 0 to 2 ticks 100-200",
     MessageFault("drop", "event", sender=0, receiver=2, p=0.3, window=(100, 200))),
    ("drop sense 0.1 to 3", MessageFault("drop", "sense", receiver=3, p=0.1)),
    ("drop cmd 1 from 4", MessageFault("drop", "cmd", sender=4, p=1.0)),
    ("delay event 5", MessageFault("delay", "event", delay_ticks=5)),
    ("delay event 5-20", MessageFault("delay", "event", delay_ticks=(5, 20))),
    ("delay event 50ms", MessageFault("delay", "event", delay_ms=50.0)),
    ("delay event 20-80ms", MessageFault("delay", "event", delay_ms=(20.0, 80.0))),
    ("delay cmd 2 12.5ms p 0.5 from 1 ticks 3-9",
     MessageFault("delay", "cmd", sender=1, p=0.5, delay_ticks=2, delay_ms=12.5, window=(3, 9))),
    ("duplicate event", MessageFault("duplicate", "event")),
    ("duplicate cmd 0.5 copies 3", MessageFault("duplicate", "cmd", p=0.5, copies=3)),
    ("reorder event", MessageFault("reorder", "event")),
    ("reorder event 0.2 by 2 30ms to 1",
     MessageFault("reorder", "event", receiver=1, p=0.2, delay_ticks=2, delay_ms=30.0)),
    ("partition 0,1,2|3,4,5", Partition(([0, 1, 2], [3, 4, 5]))),
    ("partition 0|1|2,3 ticks 0-500", Partition(([0], [1], [2, 3]), window=(0, 500))),
    ("kill 2 at 300", ProcessFault("kill", 2, 300)),
    ("freeze 1 at 10", ProcessFault("freeze", 1, 10)),
    ("freeze 1 at 10 for 50", ProcessFault("freeze", 1, 10, 50)),
    ("restart 3 at 7", ProcessFault("restart", 3, 7)),
    ("noise rel 0.01", SensorFault("noise_rel", sigma=0.01)),
    ("noise odom 0.02 agent 1 ticks 5-10", SensorFault("noise_odom", agent=1, sigma=0.02, window=(5, 10))),
    ("range 1.5", SensorFault("range", range_m=1.5)),
    ("range 2 agent 0", SensorFault("range", agent=0, range_m=2.0)),
    ("  drop   event\t0.3  ", MessageFault("drop", "event", p=0.3)),
]


@pytest.mark.parametrize("spec, fault", SHORTHAND, ids=[s for s, _ in SHORTHAND])
def test_shorthand_parses(spec, fault):
    assert parse_fault_shorthand(spec) == fault


def test_shorthand_plan_round_trips_through_dict():
    plan = plan_from_shorthand([s for s, _ in SHORTHAND if not s.startswith(("kill", "freeze", "restart"))]
                               + ["kill 2 at 300", "freeze 1 at 10 for 50", "restart 1 at 60"],
                               seed=5, n_agents=6)
    assert plan_from_dict(plan_to_dict(plan)) == plan


SHORTHAND_ERRORS = [
    ("", "--fault '': empty fault spec"),
    ("frob 1", "--fault 'frob 1': token 1 'frob': unknown fault (expected one of drop, delay, duplicate, "
               "reorder, partition, kill, freeze, restart, noise, range)"),
    ("drop", "--fault 'drop': missing channel after 'drop'"),
    ("drop evnt 0.3", "--fault 'drop evnt 0.3': token 2 'evnt': unknown channel (expected one of event, "
                      "sense, cmd)"),
    ("drop event", "--fault 'drop event': missing probability after 'event'"),
    ("drop event 1.5", "--fault 'drop event 1.5': token 3 '1.5': probability must be in [0, 1]"),
    ("drop event x", "--fault 'drop event x': token 3 'x': expected a probability (a number)"),
    ("drop event 0.3 extra", "--fault 'drop event 0.3 extra': token 4 'extra': unexpected token "
                             "(expected one of: from, to, ticks)"),
    ("drop event 0.3 from", "--fault 'drop event 0.3 from': missing value of 'from' after 'from'"),
    ("drop event 0.3 from x", "--fault 'drop event 0.3 from x': token 5 'x': expected an agent id "
                              "(a non-negative integer)"),
    ("drop event 0.3 from 1 from 2", "--fault 'drop event 0.3 from 1 from 2': token 6 'from': given twice"),
    ("drop event 0.3 ticks 5-5", "--fault 'drop event 0.3 ticks 5-5': token 5 '5-5': empty window: "
                                 "[from_tick, to_tick) needs from_tick < to_tick"),
    ("drop event 0.3 ticks 9-5", "--fault 'drop event 0.3 ticks 9-5': token 5 '9-5': empty window: "
                                 "[from_tick, to_tick) needs from_tick < to_tick"),
    ("drop event 0.3 ticks 5", "--fault 'drop event 0.3 ticks 5': token 5 '5': expected a tick window A-B"),
    ("drop sense 0.3 from 1", "--fault 'drop sense 0.3 from 1': token 5 '1': sense replies come from the "
                              "world; name the agent with receiver"),
    ("drop cmd 0.3 to 1", "--fault 'drop cmd 0.3 to 1': token 5 '1': commands go to the world; name the "
                          "agent with sender"),
    ("delay event", "--fault 'delay event': missing delay after 'event'"),
    ("delay event soon", "--fault 'delay event soon': token 3 'soon': expected a delay: D or A-B (ticks), "
                         "Xms or X-Yms"),
    ("delay event 0.5", "--fault 'delay event 0.5': token 3 '0.5': expected a delay: D or A-B (ticks), "
                        "Xms or X-Yms"),
    ("delay event 9-3", "--fault 'delay event 9-3': token 3 '9-3': delay range [lo, hi] needs lo <= hi"),
    ("delay event 3 4", "--fault 'delay event 3 4': token 4 '4': a second delay in ticks"),
    ("delay event 3 p 2", "--fault 'delay event 3 p 2': token 5 '2': probability must be in [0, 1]"),
    ("duplicate event copies 0", "--fault 'duplicate event copies 0': token 4 '0': extra copies must be an "
                                 "integer >= 1"),
    ("reorder event by 0", "--fault 'reorder event by 0': token 4 '0': delay must be >= 1 ticks"),
    ("reorder event by x", "--fault 'reorder event by x': token 4 'x': expected a delay: D or A-B (ticks), "
                           "Xms or X-Yms"),
    ("reorder sense", "--fault 'reorder sense': token 1 'reorder': not defined on channel 'sense' "
                      "(allowed: drop, delay)"),
    ("duplicate sense", "--fault 'duplicate sense': token 1 'duplicate': not defined on channel 'sense' "
                        "(allowed: drop, delay)"),
    ("partition 0,1", "--fault 'partition 0,1': token 2 '0,1': a partition needs two or more groups of "
                      "agent ids"),
    ("partition 0,1|1,2", "--fault 'partition 0,1|1,2': token 2 '0,1|1,2': agent 1 is also in groups[0]"),
    ("partition 0,a|2", "--fault 'partition 0,a|2': token 2 '0,a|2': expected groups of agent ids like "
                        "0,1,2|3,4,5"),
    ("partition 0||2", "--fault 'partition 0||2': token 2 '0||2': expected groups of agent ids like "
                       "0,1,2|3,4,5"),
    ("kill 1", "--fault 'kill 1': missing 'at' after '1'"),
    ("kill 1 on 3", "--fault 'kill 1 on 3': token 3 'on': expected 'at'"),
    ("kill x at 3", "--fault 'kill x at 3': token 2 'x': expected an agent id (a non-negative integer)"),
    ("kill 1 at", "--fault 'kill 1 at': missing tick after 'at'"),
    ("kill 1 at -3", "--fault 'kill 1 at -3': token 4 '-3': expected a tick (a non-negative integer)"),
    ("kill 1 at 3 for 5", "--fault 'kill 1 at 3 for 5': token 5 'for': unexpected token"),
    ("freeze 1 at 3 for 0", "--fault 'freeze 1 at 3 for 0': token 6 '0': freeze duration must be an "
                            "integer >= 1 ticks"),
    ("noise abs 0.1", "--fault 'noise abs 0.1': token 2 'abs': expected 'rel' or 'odom'"),
    ("noise rel", "--fault 'noise rel': missing sigma after 'rel'"),
    ("noise rel 0", "--fault 'noise rel 0': token 3 '0': must be a finite number > 0 m"),
    ("range -1", "--fault 'range -1': token 2 '-1': expected a range [m] (a number)"),
    ("range 1 agent x", "--fault 'range 1 agent x': token 4 'x': expected an agent id (a non-negative "
                        "integer)"),
]


@pytest.mark.parametrize("spec, message", SHORTHAND_ERRORS, ids=[s or "<empty>" for s, _ in SHORTHAND_ERRORS])
def test_shorthand_errors_name_the_token(spec, message):
    with pytest.raises(FaultPlanError) as err:
        parse_fault_shorthand(spec)
    assert str(err.value) == message
    assert isinstance(err.value, ValueError)


def test_plan_from_shorthand_checks_agents_and_schedule():
    with pytest.raises(FaultPlanError) as err:
        plan_from_shorthand(["drop event 0.1 from 7"], seed=1, n_agents=6)
    assert str(err.value) == "--fault 'drop event 0.1 from 7': agent id out of range [0, 6) (got 7)"
    with pytest.raises(FaultPlanError) as err:
        plan_from_shorthand(["kill 1 at 5", "freeze 1 at 9"], seed=1)
    assert str(err.value) == ("--fault 'freeze 1 at 9': process[1].at_tick = 9: agent 1 is killed at tick 5 "
                              "(process[0])")
    base = plan_from_dict({"message": [{"kind": "drop", "channel": "event", "p": 0.5}]}, seed=4)
    plan = plan_from_shorthand(["noise rel 0.1"], seed=99, base=base)
    assert plan.seed == 4 and plan.message == base.message and len(plan.sensor) == 1


def _m(**kw):
    return {"message": [dict({"kind": "drop", "channel": "event", "p": 0.1}, **kw)]}


DICT_ERRORS = [
    ([], "faults = []: must be a table"),
    ({"mesage": []}, "faults.mesage = []: unknown key (allowed: seed, message, partition, process, sensor)"),
    ({"seed": -1}, "faults.seed = -1: seed must be an integer >= 0"),
    ({"seed": "7"}, "faults.seed = '7': seed must be an integer >= 0"),
    ({"message": {"kind": "drop"}}, "faults.message = {'kind': 'drop'}: must be an array of tables "
                                    "([[faults.message]])"),
    ({"message": [1]}, "faults.message[0] = 1: must be a table"),
    ({"message": [{"channel": "event"}]}, "faults.message[0].kind: required"),
    ({"message": [{"kind": "drop"}]}, "faults.message[0].channel: required"),
    ({"message": [{"kind": "drop", "channel": "event", "p": 0.1},
                  {"kind": "drop", "channel": "event", "p": 1.5}]},
     "faults.message[1].p = 1.5: probability must be in [0, 1]"),
    (_m(p=-0.1), "faults.message[0].p = -0.1: probability must be in [0, 1]"),
    (_m(p="0.3"), "faults.message[0].p = '0.3': probability must be a number"),
    (_m(p=True), "faults.message[0].p = True: probability must be a number"),
    ({"message": [{"kind": "drop", "channel": "event"}]}, "faults.message[0].p: required for kind 'drop'"),
    (_m(colour="red"), "faults.message[0].colour = 'red': unknown key (allowed: kind, channel, sender, "
                       "receiver, p, delay_ticks, delay_ms, copies, window)"),
    (_m(kind="lose"), "faults.message[0].kind = 'lose': unknown message fault kind (expected one of drop, "
                      "delay, duplicate, reorder)"),
    (_m(channel="state"), "faults.message[0].channel = 'state': unknown channel (expected one of event, "
                          "sense, cmd)"),
    (_m(sender=9), "faults.message[0].sender = 9: agent id out of range [0, 6)"),
    (_m(receiver=-1), "faults.message[0].receiver = -1: agent id must be >= 0"),
    (_m(sender=1.0), "faults.message[0].sender = 1.0: agent id must be an integer"),
    (_m(channel="sense", sender=1), "faults.message[0].sender = 1: sense replies come from the world; name "
                                    "the agent with receiver"),
    (_m(channel="cmd", receiver=1), "faults.message[0].receiver = 1: commands go to the world; name the "
                                    "agent with sender"),
    (_m(window=[5, 5]), "faults.message[0].window = [5, 5]: empty window: [from_tick, to_tick) needs "
                        "from_tick < to_tick"),
    (_m(window=[-1, 5]), "faults.message[0].window = [-1, 5]: window start must be >= 0"),
    (_m(window=[1, 2, 3]), "faults.message[0].window = [1, 2, 3]: window must be [from_tick, to_tick], two "
                           "integers"),
    (_m(window="0-5"), "faults.message[0].window = '0-5': window must be [from_tick, to_tick], two integers"),
    (_m(delay_ticks=3), "faults.message[0].delay_ticks = 3: not a field of kind 'drop'"),
    (_m(copies=2), "faults.message[0].copies = 2: not a field of kind 'drop'"),
    (_m(kind="delay", p=None), "faults.message[0].delay_ticks: kind 'delay' needs delay_ticks or delay_ms"),
    (_m(kind="delay", delay_ticks=-1), "faults.message[0].delay_ticks = -1: delay must be >= 0 ticks"),
    (_m(kind="delay", delay_ticks=[-1, 3]), "faults.message[0].delay_ticks = [-1, 3]: delay must be >= 0 "
                                            "ticks"),
    (_m(kind="delay", delay_ticks=[5, 2]), "faults.message[0].delay_ticks = [5, 2]: delay range [lo, hi] "
                                           "needs lo <= hi"),
    (_m(kind="delay", delay_ticks=2.5), "faults.message[0].delay_ticks = 2.5: delay_ticks must be an "
                                        "integer or [lo, hi]"),
    (_m(kind="delay", delay_ms=-5.0), "faults.message[0].delay_ms = -5.0: delay must be >= 0 ms"),
    (_m(kind="delay", delay_ms=[9, 1]), "faults.message[0].delay_ms = [9, 1]: delay range [lo, hi] needs "
                                        "lo <= hi"),
    (_m(kind="delay", delay_ms=float("inf")), "faults.message[0].delay_ms = inf: delay must be finite"),
    (_m(kind="delay", delay_ms="5ms"), "faults.message[0].delay_ms = '5ms': delay_ms must be a number or "
                                       "[lo, hi]"),
    (_m(kind="reorder", delay_ticks=0), "faults.message[0].delay_ticks = 0: delay must be >= 1 ticks"),
    (_m(kind="reorder", delay_ms=0), "faults.message[0].delay_ms = 0: delay must be > 0 ms"),
    (_m(kind="duplicate", copies=0), "faults.message[0].copies = 0: extra copies must be an integer >= 1"),
    (_m(kind="reorder", channel="sense"), "faults.message[0].kind = 'reorder': not defined on channel "
                                          "'sense' (allowed: drop, delay)"),
    ({"partition": [{"groups": [[0, 1]]}]}, "faults.partition[0].groups = [[0, 1]]: a partition needs two "
                                             "or more groups of agent ids"),
    ({"partition": [{"groups": [[0, 1], []]}]}, "faults.partition[0].groups[1] = []: a group must not be "
                                                 "empty"),
    ({"partition": [{"groups": [[0, 1], [1, 2]]}]}, "faults.partition[0].groups[1] = [1, 2]: agent 1 is "
                                                     "also in groups[0]"),
    ({"partition": [{"groups": [[0, 1], 2]}]}, "faults.partition[0].groups[1] = 2: a group must be a list "
                                                "of agent ids"),
    ({"partition": [{"groups": [[0, 1], [2, 9]]}]}, "faults.partition[0].groups[1] = [2, 9]: agent id 9 "
                                                     "out of range [0, 6)"),
    ({"partition": [{"groups": [[0], [1]], "window": [3, 1]}]}, "faults.partition[0].window = [3, 1]: empty "
                                                                 "window: [from_tick, to_tick) needs "
                                                                 "from_tick < to_tick"),
    ({"partition": [{}]}, "faults.partition[0].groups: required"),
    ({"process": [{"kind": "kill", "agent": 1}]}, "faults.process[0].at_tick: required"),
    ({"process": [{"kind": "crash", "agent": 1, "at_tick": 3}]},
     "faults.process[0].kind = 'crash': unknown process fault kind (expected one of kill, freeze, restart)"),
    ({"process": [{"kind": "kill", "agent": 6, "at_tick": 3}]},
     "faults.process[0].agent = 6: agent id out of range [0, 6)"),
    ({"process": [{"kind": "kill", "agent": 1, "at_tick": -3}]},
     "faults.process[0].at_tick = -3: tick must be >= 0"),
    ({"process": [{"kind": "kill", "agent": 1, "at_tick": 3, "duration_ticks": 5}]},
     "faults.process[0].duration_ticks = 5: not a field of kind 'kill'"),
    ({"process": [{"kind": "freeze", "agent": 1, "at_tick": 3, "duration_ticks": 0}]},
     "faults.process[0].duration_ticks = 0: freeze duration must be an integer >= 1 ticks"),
    ({"process": [{"kind": "kill", "agent": 1, "at_tick": 5}, {"kind": "restart", "agent": 1, "at_tick": 9}]},
     "faults.process[1].at_tick = 9: agent 1 is killed at tick 5 (process[0])"),
    ({"process": [{"kind": "freeze", "agent": 1, "at_tick": 5, "duration_ticks": 10},
                  {"kind": "kill", "agent": 1, "at_tick": 14}]},
     "faults.process[1].at_tick = 14: agent 1 is frozen from tick 5 to 15 (process[0])"),
    ({"process": [{"kind": "freeze", "agent": 1, "at_tick": 5},
                  {"kind": "restart", "agent": 1, "at_tick": 900}]},
     "faults.process[1].at_tick = 900: agent 1 is frozen from tick 5 (process[0])"),
    ({"process": [{"kind": "restart", "agent": 1, "at_tick": 5}, {"kind": "restart", "agent": 1, "at_tick": 5}]},
     "faults.process[1].at_tick = 5: agent 1 already has a process fault at tick 5 (process[0])"),
    ({"process": [{"kind": "restart", "agent": 1, "at_tick": 8, "extra": 1}]},
     "faults.process[0].extra = 1: unknown key (allowed: kind, agent, at_tick, duration_ticks)"),
    ({"sensor": [{"kind": "noise_rel"}]}, "faults.sensor[0].sigma: required for kind 'noise_rel'"),
    ({"sensor": [{"kind": "noise_rel", "sigma": -0.1}]}, "faults.sensor[0].sigma = -0.1: must be a finite "
                                                          "number > 0 m"),
    ({"sensor": [{"kind": "noise_odom", "sigma": 0.1, "range_m": 2}]},
     "faults.sensor[0].range_m = 2: not a field of kind 'noise_odom'"),
    ({"sensor": [{"kind": "range"}]}, "faults.sensor[0].range_m: required for kind 'range'"),
    ({"sensor": [{"kind": "range", "range_m": 0}]}, "faults.sensor[0].range_m = 0: must be a finite number "
                                                     "> 0 m"),
    ({"sensor": [{"kind": "range", "range_m": 1, "sigma": 0.1}]},
     "faults.sensor[0].sigma = 0.1: not a field of kind 'range'"),
    ({"sensor": [{"kind": "blur", "sigma": 1}]}, "faults.sensor[0].kind = 'blur': unknown sensor fault kind "
                                                  "(expected one of noise_rel, noise_odom, range)"),
    ({"sensor": [{"kind": "range", "range_m": 1, "agent": 7}]},
     "faults.sensor[0].agent = 7: agent id out of range [0, 6)"),
]


@pytest.mark.parametrize("d, message", DICT_ERRORS, ids=[m.split(":")[0] for _, m in DICT_ERRORS])
def test_dict_errors_name_key_path_and_value(d, message):
    with pytest.raises(FaultPlanError) as err:
        plan_from_dict(d, seed=1, n_agents=6)
    assert str(err.value) == message


def test_direct_construction_validates():
    with pytest.raises(FaultPlanError, match=r"^p = 1.5: probability must be in \[0, 1\]$"):
        MessageFault("drop", "event", p=1.5)
    with pytest.raises(FaultPlanError, match=r"^message\[0\] = 'x': expected a MessageFault$"):
        FaultPlan(0, message=("x",))
    f = MessageFault("delay", "event", delay_ticks=[2, 4], delay_ms=[1, 2])
    assert f.delay_ticks == (2, 4) and f.delay_ms == (1.0, 2.0)
    with pytest.raises(AttributeError):
        f.p = 0.5  # frozen


def test_check_agents_without_prefix():
    plan = FaultPlan(0, message=(MessageFault("drop", "event", receiver=4, p=0.5),))
    check_agents(plan, 5)
    with pytest.raises(FaultPlanError, match=r"^message\[0\].receiver = 4: agent id out of range \[0, 4\)$"):
        check_agents(plan, 4)


def test_add_appends_and_keeps_earlier_decisions():
    a = FaultPlan(3, message=(MessageFault("drop", "event", p=0.5),))
    b = a.add(MessageFault("delay", "event", delay_ticks=(1, 9)), SensorFault("range", range_m=1.0))
    assert b.message[0] == a.message[0] and len(b.message) == 2 and len(b.sensor) == 1
    for seq in range(200):
        assert decide(a, "event", 0, 1, seq, 0).dropped == decide(b, "event", 0, 1, seq, 0).dropped


# =========================================================================== decisions

def _mixed_plan(seed: int) -> FaultPlan:
    return plan_from_shorthand(["drop event 0.3", "delay event 0-6 5-40ms", "duplicate event 0.2 copies 2",
                                "reorder event 0.1", "delay cmd 1-3", "drop sense 0.2"], seed=seed)


def _decisions(seed: int) -> list:
    plan = _mixed_plan(seed)
    out = []
    for seq in range(300):
        for s, r in ((0, 1), (1, 0), (2, 5)):
            d = decide(plan, "event", s, r, seq, seq)
            out.append([d.deliver_copies, d.delay_ticks, d.delay_ms, d.reordered, list(d.reasons)])
        d = decide(plan, "cmd", 3, WORLD, seq, seq)
        out.append([d.deliver_copies, d.delay_ticks])
    out.append(sense_noise(plan_from_shorthand(["noise rel 0.1"], seed=seed), 3, 17, (4, 2)).tolist())
    return out


_SUBPROCESS = """
import json, sys
sys.path.insert(0, {tests!r})
from test_faults import _decisions
print(json.dumps(_decisions(int(sys.argv[1]))))
"""


def _decisions_in_subprocess(seed: int, hashseed: str) -> list:
    env = dict(os.environ, PYTHONHASHSEED=hashseed)
    out = subprocess.run([sys.executable, "-c", _SUBPROCESS.format(tests=str(ROOT / "tests")), str(seed)],
                         env=env, cwd=ROOT, capture_output=True, text=True, check=True, timeout=120)
    return json.loads(out.stdout)


def test_decisions_are_the_same_in_any_process():
    here = json.loads(json.dumps(_decisions(11)))
    assert _decisions_in_subprocess(11, "1") == here
    assert _decisions_in_subprocess(11, "2") == here
    other = _decisions(12)
    assert other != here
    # not just different somewhere: the drop patterns differ substantially
    drops = [sum(1 for a, b in zip(here, other) if (a[0] == 0) != (b[0] == 0))]
    assert drops[0] > 50


def test_clean_plans_and_self_links():
    assert decide(FaultPlan.empty(1), "event", 0, 1, 5, 5) is CLEAN
    plan = plan_from_shorthand(["drop event 1", "partition 0|1"], seed=1)
    assert decide(plan, "event", 2, 2, 5, 5) is CLEAN  # a process always hears itself
    assert decide(plan, "event", 0, 1, 5, 5).dropped
    assert CLEAN.clean and not CLEAN.dropped and CLEAN == Decision(1, 0, 0.0, False, ())


@pytest.mark.parametrize("p", [0.05, 0.3, 0.5, 0.9])
def test_drop_rate_within_binomial_bound(p):
    n = 10_000
    plan = plan_from_shorthand([f"drop event {p}"], seed=2024)
    dropped = sum(decide(plan, "event", 1, 2, seq, 0).dropped for seq in range(n))
    assert abs(dropped - n * p) <= 4 * math.sqrt(n * p * (1 - p))


def test_drop_extremes_and_monotone_in_p():
    never = plan_from_shorthand(["drop event 0"], seed=1)
    always = plan_from_shorthand(["drop event 1"], seed=1)
    assert not any(decide(never, "event", 0, 1, s, 0).dropped for s in range(1000))
    assert all(decide(always, "event", 0, 1, s, 0).dropped for s in range(1000))
    def dropped(p):
        plan = plan_from_shorthand([f"drop event {p}"], seed=8)
        return {s for s in range(3000) if decide(plan, "event", 0, 1, s, 0).dropped}

    assert dropped(0.2) < dropped(0.5)  # u < p: raising p drops a superset


def test_links_are_independent():
    plan = plan_from_shorthand(["drop event 0.5"], seed=3)
    a = [decide(plan, "event", 0, 1, s, 0).dropped for s in range(2000)]
    b = [decide(plan, "event", 0, 2, s, 0).dropped for s in range(2000)]
    c = [decide(plan, "event", 1, 0, s, 0).dropped for s in range(2000)]
    agree_ab = sum(x == y for x, y in zip(a, b)) / 2000
    agree_ac = sum(x == y for x, y in zip(a, c)) / 2000
    assert 0.45 < agree_ab < 0.55 and 0.45 < agree_ac < 0.55


@given(st.integers(0, 300), st.integers(0, 1000))
def test_windows_are_half_open(tick, seq):
    plan = plan_from_shorthand(["drop event 1 ticks 100-200", "delay cmd 4 ticks 50-60"], seed=0)
    assert decide(plan, "event", 0, 1, seq, tick).dropped == (100 <= tick < 200)
    assert decide(plan, "cmd", 0, WORLD, seq, tick).delay_ticks == (4 if 50 <= tick < 60 else 0)


def test_filters_on_sender_receiver_and_channel():
    plan = plan_from_shorthand(["drop event 1 from 0 to 2", "drop cmd 1 from 3", "drop sense 1 to 4"], seed=0)
    assert decide(plan, "event", 0, 2, 1, 1).dropped
    assert not decide(plan, "event", 2, 0, 1, 1).dropped
    assert not decide(plan, "event", 0, 1, 1, 1).dropped
    assert decide(plan, "cmd", 3, WORLD, 1, 1).dropped and not decide(plan, "cmd", 2, WORLD, 1, 1).dropped
    assert decide(plan, "sense", WORLD, 4, 1, 1).dropped and not decide(plan, "sense", WORLD, 3, 1, 1).dropped
    assert not decide(plan, "event", 3, 0, 1, 1).dropped  # cmd fault does not touch events


@given(st.integers(0, 7), st.integers(0, 7), st.integers(0, 50), st.integers(0, 100))
def test_partitions_are_symmetric_and_event_only(a, b, seq, tick):
    plan = plan_from_shorthand(["partition 0,1,2|3,4,5 ticks 10-60"], seed=0)
    ab = decide(plan, "event", a, b, seq, tick).dropped
    assert ab == decide(plan, "event", b, a, seq, tick).dropped
    cross = a != b and {a, b} <= set(range(6)) and ((a < 3) != (b < 3))
    assert ab == (cross and 10 <= tick < 60)
    assert not decide(plan, "cmd", a, WORLD, seq, tick).dropped
    if ab:
        assert decide(plan, "event", a, b, seq, tick).reasons == ("partition[0]",)


def test_composition_order():
    plan = plan_from_shorthand(["delay event 3", "drop event 1 ticks 0-10", "delay event 2 10ms",
                                "duplicate event copies 2", "duplicate event", "reorder event by 2 7ms"], seed=0)
    d = decide(plan, "event", 0, 1, 5, 5)
    assert d.dropped and d.reasons == ("drop[1]",) and d.delay_ticks == 0
    d = decide(plan, "event", 0, 1, 5, 15)
    assert d == Decision(deliver_copies=4, delay_ticks=3 + 2 + 2, delay_ms=10.0 + 7.0, reordered=True,
                         reasons=("delay[0]", "delay[2]", "duplicate[3]", "duplicate[4]", "reorder[5]"))
    two_reorders = plan_from_shorthand(["reorder event", "reorder event by 3"], seed=0)
    d = decide(two_reorders, "event", 0, 1, 0, 0)
    assert d.reordered and d.delay_ticks == 1  # one hold however many reorders fire


def test_random_delay_ranges_are_inclusive_and_deterministic():
    plan = plan_from_shorthand(["delay event 2-5 10-20ms"], seed=6)
    ticks = [decide(plan, "event", 0, 1, s, 0).delay_ticks for s in range(2000)]
    ms = [decide(plan, "event", 0, 1, s, 0).delay_ms for s in range(2000)]
    assert set(ticks) == {2, 3, 4, 5}
    assert all(10.0 <= x < 20.0 for x in ms) and max(ms) - min(ms) > 9.0
    assert ticks == [decide(plan, "event", 0, 1, s, 0).delay_ticks for s in range(2000)]


def test_arrival_tick():
    plan = plan_from_shorthand(["drop event 0.3", "delay event 0-4", "reorder event 0.2"], seed=9)
    for seq in range(500):
        sent = 100 + seq
        d = decide(plan, "event", 2, 3, seq, sent)
        a = arrival_tick(plan, "event", 2, 3, seq, sent)
        if d.dropped:
            assert a is None
        else:
            assert a == sent + d.delay_ticks


# --- sensors

def test_sense_noise_is_deterministic_and_keyed():
    plan = plan_from_shorthand(["noise rel 0.1", "noise odom 0.02 agent 1 ticks 0-10"], seed=4)
    a = sense_noise(plan, 2, 7, (3, 2))
    assert a.shape == (3, 2) and np.array_equal(a, sense_noise(plan, 2, 7, (3, 2)))
    assert not np.array_equal(a, sense_noise(plan, 2, 8, (3, 2)))
    assert not np.array_equal(a, sense_noise(plan, 3, 7, (3, 2)))
    assert not np.array_equal(a, sense_noise(plan_from_shorthand(["noise rel 0.1"], seed=5), 2, 7, (3, 2)))
    assert not np.array_equal(a, sense_noise(plan, 2, 7, (3, 2), kind="noise_odom"))
    assert np.array_equal(sense_noise(plan, 2, 7, 2, kind="noise_odom"), np.zeros(2))  # agent 1 only
    assert sense_noise(plan, 1, 7, 2, kind="noise_odom").any()
    assert not sense_noise(plan, 1, 10, 2, kind="noise_odom").any()  # outside window
    assert not sense_noise(FaultPlan.empty(), 0, 0, (5, 2)).any()
    with pytest.raises(ValueError):
        sense_noise(plan, 0, 0, 2, kind="range")


def test_sense_noise_statistics_and_variances_add():
    plan = plan_from_shorthand(["noise rel 0.03", "noise rel 0.04"], seed=1)
    x = np.concatenate([sense_noise(plan, 0, t, (50, 2)).ravel() for t in range(200)])
    assert abs(x.mean()) < 4 * 0.05 / math.sqrt(x.size)
    assert abs(x.std() - 0.05) < 0.002  # sqrt(0.03² + 0.04²)


def test_range_mask():
    plan = plan_from_shorthand(["range 2", "range 1 agent 0 ticks 0-5"], seed=0)
    rel = np.array([[0.5, 0.0], [1.5, 0.0], [0.0, -2.0], [3.0, 3.0]])
    assert range_mask(plan, 1, 0, rel).tolist() == [True, True, True, False]
    assert range_mask(plan, 0, 0, rel).tolist() == [True, False, False, False]
    assert range_mask(plan, 0, 5, rel).tolist() == [True, True, True, False]
    assert sense_range_m(plan, 0, 3) == 1.0 and sense_range_m(FaultPlan.empty(), 0, 3) == math.inf
    assert range_mask(FaultPlan.empty(), 0, 0, rel).all()
    assert range_mask(plan, 1, 0, np.zeros((0, 2))).shape == (0,)


# --- processes

def test_process_schedule():
    plan = plan_from_shorthand(["kill 2 at 30", "freeze 1 at 10 for 5", "restart 1 at 15", "freeze 0 at 10",
                                "restart 3 at 10"], seed=0)
    assert [(f.kind, f.agent) for f in process_actions_at(plan, 10)] == [("freeze", 0), ("freeze", 1),
                                                                          ("restart", 3)]
    assert process_actions_at(plan, 11) == []
    assert [(f.kind, f.agent) for f in process_actions_at(plan, 15)] == [("restart", 1)]
    assert [f.agent for f in process_resumes_at(plan, 15)] == [1]
    assert process_resumes_at(plan, 10) == []
    assert ProcessFault("freeze", 0, 10).until_tick is None and ProcessFault("kill", 0, 1).until_tick is None


# =========================================================================== FaultyTransport

def _match(expr: str, key: str) -> bool:
    a, b = expr.split("/"), key.split("/")
    return len(a) == len(b) and all(x == "*" or x == y for x, y in zip(a, b))


class _Handle:
    def __init__(self, lst, item):
        self.lst, self.item = lst, item

    def close(self):
        if self.item in self.lst:
            self.lst.remove(self.item)


class FakeBus:
    """A tiny synchronous in-memory pub/sub for these tests."""

    def __init__(self):
        self.subs: list = []
        self.queryables: list = []


class FakeTransport:
    def __init__(self, bus: FakeBus, run: str = "test"):
        self.bus, self.run, self.closed = bus, run, False

    def put(self, key, payload):
        for expr, cb in list(self.bus.subs):
            if _match(expr, key):
                cb(key, payload)

    def subscribe(self, key_expr, callback, remote_only=False):
        item = (key_expr, callback)
        self.bus.subs.append(item)
        return _Handle(self.bus.subs, item)

    def queryable(self, key_expr, handler):
        item = (key_expr, handler)
        self.bus.queryables.append(item)
        return _Handle(self.bus.queryables, item)

    def get(self, key, payload=b"", timeout_s=1.0):
        replies = [h(key, payload) for expr, h in self.bus.queryables if _match(expr, key)]
        return [r for r in replies if r is not None]

    def liveliness_token(self, key):
        return _Handle([], None)

    def watch_liveliness(self, key_expr, callback, history=True):
        return _Handle([], None)

    def close(self):
        self.closed = True


def _payload(seq: int, tick: int) -> bytes:
    return f"{seq}:{tick}".encode()


def _seq_of(payload: bytes) -> int | None:
    return int(payload.split(b":")[0])


def _tick_of(payload: bytes) -> int | None:
    return int(payload.split(b":")[1])


class Clock:
    def __init__(self):
        self.tick = 0

    def __call__(self):
        return self.tick


def _pair(plan, me=1, realtime=False, fault_log_size=1000, inner_factory=None):
    """A sender transport and a faulty receiver ``me`` on one bus."""
    if inner_factory is None:
        bus = FakeBus()
        inner_factory = lambda: FakeTransport(bus)  # noqa: E731
    clock = Clock()
    counters = FaultCounters()
    sender = inner_factory()
    rx = FaultyTransport(inner_factory(), plan, me, clock, counters, default_channel_of, _seq_of,
                         tick_of=_tick_of, realtime=realtime, fault_log_size=fault_log_size)
    got: list = []
    rx.subscribe("event/*", lambda k, p: got.append((clock.tick, k, p)))
    return sender, rx, clock, counters, got


def test_faulty_transport_is_a_transport():
    rx = _pair(FaultPlan.empty())[1]
    assert isinstance(rx, Transport)
    assert rx.run == "test"
    with pytest.raises(ValueError):
        FaultyTransport(FakeTransport(FakeBus()), FaultPlan.empty(), "agent", Clock(), FaultCounters(),
                        default_channel_of, _seq_of)


def test_default_channel_of():
    assert default_channel_of("event/3") == ("event", 3)
    assert default_channel_of("cmd/12") == ("cmd", 12)
    assert default_channel_of("sense/4") == ("sense", WORLD)
    for key in ("clock", "ready/3", "state", "alive/2", "event/x", "event/1/2"):
        assert default_channel_of(key) is None


def test_clean_plan_passes_everything_through():
    sender, rx, clock, counters, got = _pair(FaultPlan.empty())
    for s in range(10):
        sender.put("event/0", _payload(s, s))
    assert [p for _, _, p in got] == [_payload(s, s) for s in range(10)]
    c = counters.to_dict()["event"]
    assert c["received"] == c["delivered"] == 10 and c["dropped"] == 0
    assert counters.violations() == []


def test_drops_duplicates_and_counters():
    plan = plan_from_shorthand(["drop event 0.3", "duplicate event 0.25 copies 2"], seed=5)
    tx = FaultyTransport(FakeTransport(FakeBus()), plan, 1, Clock(), FaultCounters(), default_channel_of,
                         _seq_of)
    bus = tx.inner.bus
    sender = FaultyTransport(FakeTransport(bus), plan, 0, Clock(), FaultCounters(), default_channel_of, _seq_of)
    got = []
    tx.subscribe("event/*", lambda k, p: got.append(p))
    n = 2000
    for s in range(n):
        sender.put("event/0", _payload(s, 0))
    expected = []
    for s in range(n):
        d = decide(plan, "event", 0, 1, s, 0)
        expected += [_payload(s, 0)] * d.deliver_copies
    assert got == expected
    c = tx.counters.to_dict()["event"]
    assert sender.counters.get("event", "published") == n == c["received"]
    assert c["dropped"] == sum(decide(plan, "event", 0, 1, s, 0).dropped for s in range(n))
    assert c["duplicated"] == sum(max(0, decide(plan, "event", 0, 1, s, 0).deliver_copies - 1) for s in range(n))
    assert c["delivered"] == len(got)
    assert c["received"] == c["dropped"] + c["delivered"] - c["duplicated"]
    assert tx.counters.violations() == []


def test_delayed_messages_released_exactly_at_due_tick():
    plan = plan_from_shorthand(["delay event 0-5", "drop event 0.1"], seed=13)
    sender, rx, clock, counters, got = _pair(plan)
    sent = {}
    for tick in range(60):
        clock.tick = tick
        if tick < 40:
            for src in (0, 2):
                seq = tick
                sender.put(f"event/{src}", _payload(seq, tick))
                sent[(src, seq)] = tick
        before = {(k, p) for _, k, p in got}
        rx.release_due(tick)
        # nothing due later than now has been delivered
        for t, k, p in got:
            assert t <= tick
        assert before <= {(k, p) for _, k, p in got}
    arrivals = {(int(k.split("/")[1]), _seq_of(p)): t for t, k, p in got}
    for (src, seq), tick in sent.items():
        expected = arrival_tick(plan, "event", src, 1, seq, tick)
        assert arrivals.get((src, seq)) == expected
    c = counters.to_dict()["event"]
    assert c["pending"] == 0 and c["delayed"] > 0 and counters.violations() == []


def test_release_order_is_deterministic_not_arrival_order():
    plan = plan_from_shorthand(["delay event 2"], seed=0)
    orders = []
    for src_order in ((0, 2, 3), (3, 2, 0)):
        sender, rx, clock, counters, got = _pair(plan)
        for src in src_order:
            sender.put(f"event/{src}", _payload(7, 0))
        rx.release_due(1)
        assert got == []
        assert rx.pending() == 3
        rx.release_due(2)
        orders.append([k for _, k, _ in got])
    assert orders[0] == orders[1] == ["event/0", "event/2", "event/3"]


def test_reorder_later_event_arrives_first():
    plan = plan_from_shorthand(["reorder event ticks 5-6"], seed=0)
    sender, rx, clock, counters, got = _pair(plan)
    for tick in range(4, 9):
        clock.tick = tick
        sender.put("event/0", _payload(tick, tick))   # fresh message of the tick arrives ...
        rx.release_due(tick)                          # ... then the owner releases what is due
    seqs = [(t, _seq_of(p)) for t, _, p in got]
    assert seqs == [(4, 4), (6, 6), (6, 5), (7, 7), (8, 8)]
    c = counters.to_dict()["event"]
    assert c["reordered"] == 1 and c["delayed"] == 1 and counters.violations() == []
    assert arrival_tick(plan, "event", 0, 1, 5, 5) == 6


def test_self_messages_and_unfaulted_keys_pass_through_uncounted():
    plan = plan_from_shorthand(["drop event 1", "drop cmd 1"], seed=0)
    sender, rx, clock, counters, got = _pair(plan, me=1)
    other = []
    rx.subscribe("ready/*", lambda k, p: other.append(p))
    sender.put("event/1", _payload(0, 0))   # my own event comes back to me
    sender.put("event/0", _payload(0, 0))   # dropped
    sender.put("ready/0", b"anything")
    assert [k for _, k, _ in got] == ["event/1"] and other == [b"anything"]
    assert counters.get("event", "received") == 1 and counters.get("event", "dropped") == 1


def test_rejected_payloads_are_counted_not_raised():
    sender, rx, clock, counters, got = _pair(FaultPlan.empty())
    sender.put("event/0", b"garbage")
    rx2 = FaultyTransport(FakeTransport(FakeBus()), FaultPlan.empty(), 1, Clock(), counters,
                          default_channel_of, lambda p: None)
    rx2.subscribe("event/*", lambda k, p: got.append(p))
    rx2.inner.put("event/0", _payload(1, 1))
    assert got == [] and counters.get("event", "rejected") == 2 and counters.violations() == []
    assert [e["action"] for e in rx.fault_log()] == ["reject"]


def test_raising_callback_does_not_break_release():
    plan = plan_from_shorthand(["delay event 1"], seed=0)
    sender, rx, clock, counters, got = _pair(plan)
    rx.subscribe("event/*", lambda k, p: 1 / 0)
    sender.put("event/0", _payload(0, 0))
    assert rx.release_due(1) == 2  # one message per subscription
    assert len(got) == 1


def test_closed_subscription_and_close_discard_held_messages():
    plan = plan_from_shorthand(["delay event 3"], seed=0)
    sender, rx, clock, counters, got = _pair(plan)
    extra = []
    handle = rx.subscribe("event/*", lambda k, p: extra.append(p))
    sender.put("event/0", _payload(0, 0))
    handle.close()
    rx.release_due(3)
    assert extra == [] and len(got) == 1
    sender.put("event/0", _payload(1, 1))
    rx.close()
    rx.close()  # idempotent
    c = counters.to_dict()["event"]
    assert c["discarded"] == 2 and c["pending"] == 0 and rx.inner.closed
    assert counters.violations() == []


def test_fault_log_is_bounded_and_keeps_the_newest():
    plan = plan_from_shorthand(["drop event 1 from 0", "duplicate event from 2"], seed=0)
    sender, rx, clock, counters, got = _pair(plan, fault_log_size=5)
    for s in range(8):
        sender.put("event/0", _payload(s, s))
    sender.put("event/2", _payload(9, 9))
    log = rx.fault_log()
    assert len(log) == 5 and log[-1]["action"] == "duplicate" and log[-1]["copies"] == 2
    assert log[0] == {"channel": "event", "sender": 0, "receiver": 1, "seq": 4, "tick": 4, "action": "drop",
                      "reasons": ["drop[0]"], "copies": 0, "delay_ticks": 0, "delay_ms": 0.0}
    quiet = _pair(plan, fault_log_size=0)
    quiet[0].put("event/0", _payload(0, 0))
    assert quiet[1].fault_log() == []


def test_debug_log_names_the_link(caplog):
    plan = plan_from_shorthand(["drop event 1"], seed=0)
    sender, rx, clock, counters, got = _pair(plan)
    with caplog.at_level("DEBUG", logger="swarm.faults.layer"):
        sender.put("event/0", _payload(3, 0))
    assert "fault drop channel=event sender=0 receiver=1 seq=3" in caplog.text


def test_windows_use_the_message_tick_not_the_clock():
    plan = plan_from_shorthand(["drop event 1 ticks 10-20"], seed=0)
    sender, rx, clock, counters, got = _pair(plan)
    clock.tick = 15
    sender.put("event/0", _payload(0, 5))     # sent at tick 5: outside the window
    sender.put("event/0", _payload(1, 12))    # inside
    assert [_seq_of(p) for _, _, p in got] == [0]


def test_cmd_faults_at_the_world():
    plan = plan_from_shorthand(["drop cmd 1 from 2 ticks 3-4", "delay cmd 2 from 1"], seed=0)
    bus = FakeBus()
    clock, counters = Clock(), FaultCounters()
    world = FaultyTransport(FakeTransport(bus), plan, "world", clock, counters, default_channel_of, _seq_of,
                            tick_of=_tick_of)
    got = []
    world.subscribe("cmd/*", lambda k, p: got.append((clock.tick, k, _seq_of(p))))
    agent = FakeTransport(bus)
    for tick in range(6):
        clock.tick = tick
        for i in range(3):
            agent.put(f"cmd/{i}", _payload(tick, tick))
        world.release_due(tick)
        for i in range(3):
            a = arrival_tick(plan, "cmd", i, WORLD, tick, tick)
            expected = a is not None and a <= tick
            assert ((tick, f"cmd/{i}", tick) in got) == expected
    assert (3, "cmd/2", 3) not in got and (5, "cmd/1", 3) in got
    assert counters.violations() == []


def test_sense_faults_lockstep():
    plan = plan_from_shorthand(["drop sense 1 to 1 ticks 2-3", "delay sense 2 to 1 ticks 5-100"], seed=0)
    bus = FakeBus()
    clock = Clock()
    world = FakeTransport(bus)
    world.queryable("sense/*", lambda k, p: f"reply@{clock.tick}".encode())
    counters = FaultCounters()
    agent = FaultyTransport(FakeTransport(bus), plan, 1, clock, counters, default_channel_of, _seq_of)
    other = FaultyTransport(FakeTransport(bus), plan, 0, clock, counters, default_channel_of, _seq_of)
    seen = {}
    for tick in range(9):
        clock.tick = tick
        seen[tick] = agent.get("sense/1")
        assert other.get("sense/0") == [f"reply@{tick}".encode()]
    assert seen[2] == []                                   # dropped
    assert seen[4] == [b"reply@4"]
    assert seen[5] == [b"reply@3"] and seen[8] == [b"reply@6"]  # two ticks stale
    c = counters.to_dict()["sense"]
    assert c["received"] == 18 and c["dropped"] == 1 and c["delayed"] == 4
    assert counters.violations() == []
    # a delay with no reply old enough counts as a drop
    late = FaultyTransport(FakeTransport(bus), plan_from_shorthand(["delay sense 3"], seed=0), 2, clock,
                           FaultCounters(), default_channel_of, _seq_of)
    clock.tick = 0
    assert late.get("sense/2") == [] and late.counters.get("sense", "dropped") == 1


def test_realtime_delay_uses_ms_and_timer_stops_on_close():
    plan = plan_from_shorthand(["delay event 100 40ms"], seed=0)
    bus = FakeBus()
    counters = FaultCounters()
    rx = FaultyTransport(FakeTransport(bus), plan, 1, Clock(), counters, default_channel_of, _seq_of,
                         realtime=True)
    arrived = threading.Event()
    stamps = []
    rx.subscribe("event/*", lambda k, p: (stamps.append(time.monotonic()), arrived.set()))
    t0 = time.monotonic()
    FakeTransport(bus).put("event/0", _payload(0, 0))
    assert stamps == [] and rx.release_due(10**6) == 0
    assert arrived.wait(5.0)
    assert stamps[0] - t0 >= 0.039
    timer = rx._timer
    assert timer is not None and timer.is_alive()
    FakeTransport(bus).put("event/0", _payload(1, 0))  # still held at close: discarded
    rx.close()
    assert not timer.is_alive()
    c = counters.to_dict()["event"]
    assert c["delivered"] == 1 and c["discarded"] == 1 and counters.violations() == []


def test_realtime_sense_delay_sleeps():
    plan = plan_from_shorthand(["delay sense 30ms"], seed=0)
    bus = FakeBus()
    FakeTransport(bus).queryable("sense/*", lambda k, p: b"r")
    agent = FaultyTransport(FakeTransport(bus), plan, 0, Clock(), FaultCounters(), default_channel_of, _seq_of,
                            realtime=True)
    t0 = time.monotonic()
    assert agent.get("sense/0") == [b"r"]
    assert time.monotonic() - t0 >= 0.029
    agent.close()


def test_realtime_holds_on_a_fake_clock():
    """The realtime sense delay sleeps on the layer's clock, and held events are released by
    the timer thread when the clock reaches them (a fake one jumps: no real waiting)."""
    from swarm.clock import FakeClock
    plan = plan_from_shorthand(["delay sense 30ms", "delay event 100 40ms"], seed=0)
    bus = FakeBus()
    FakeTransport(bus).queryable("sense/*", lambda k, p: b"r")
    clock = FakeClock(5.0)
    agent = FaultyTransport(FakeTransport(bus), plan, 0, Clock(), FaultCounters(), default_channel_of, _seq_of,
                            realtime=True, clock=clock)
    t0 = time.monotonic()
    assert agent.get("sense/0") == [b"r"] and clock.sleeps == [0.03] and clock.now() == pytest.approx(5.03)
    arrived = threading.Event()
    at = []
    agent.subscribe("event/*", lambda k, p: (at.append(clock.now()), arrived.set()))
    FakeTransport(bus).put("event/1", _payload(0, 0))
    assert arrived.wait(5.0) and at[0] >= 5.03 + 0.04 - 1e-9
    assert time.monotonic() - t0 < 2.0
    agent.close()


@given(st.integers(0, 2**32), st.lists(st.tuples(st.integers(0, 3), st.booleans()), max_size=80))
@settings(max_examples=60, deadline=None)
def test_counter_identities_hold_at_every_moment(seed, script):
    plan = plan_from_shorthand(["drop event 0.2", "delay event 0-3", "duplicate event 0.3 copies 2",
                                "reorder event 0.2", "partition 0|2 ticks 0-10"], seed=seed)
    sender, rx, clock, counters, got = _pair(plan)
    seq = {0: 0, 2: 0, 3: 0}
    for step, (src_i, advance) in enumerate(script):
        src = (0, 2, 3, 3)[src_i]
        sender.put(f"event/{src}", _payload(seq[src], clock.tick))
        seq[src] += 1
        if advance:
            clock.tick += 1
            rx.release_due(clock.tick)
        assert counters.violations() == []
        assert counters.get("event", "pending") == rx.pending()
    rx.release_due(clock.tick + 10)
    c = counters.to_dict()["event"]
    assert c["pending"] == 0 and c["received"] == len(script)
    assert c["delivered"] == len(got)
    assert c["received"] == c["dropped"] + c["delivered"] - c["duplicated"]


def test_counters_merge_and_to_dict():
    a, b = FaultCounters(), FaultCounters()
    a.add("event", "received", 3)
    a.add("event", "delivered", 3)
    b.add("event", "received", 2)
    b.add("event", "dropped", 2)
    b.add("cmd", "published", 5)
    m = FaultCounters.merge(a, b.to_dict())
    d = m.to_dict()
    assert d["event"]["received"] == 5 and d["event"]["dropped"] == 2 and d["cmd"]["published"] == 5
    assert d["total"]["received"] == 5 and d["total"]["published"] == 5
    assert m.violations() == []
    json.dumps(d)
    bad = FaultCounters()
    bad.add("sense", "received")
    assert bad.violations() and "sense: received 1" in bad.violations()[0]
    with pytest.raises(ValueError):
        FaultCounters.merge({"event": {"lost": 1}})


# --- the real in-memory backend, when present

def test_against_memory_backend():
    memory = pytest.importorskip("swarm.transport.memory")
    bus = memory.MemoryBus()
    plan = plan_from_shorthand(["drop event 0.3 from 0", "delay event 1-2 from 2", "duplicate event from 3",
                                "delay sense 1 to 1"], seed=21)
    clock = Clock()
    counters = FaultCounters()
    world = bus.transport("mem")
    world.queryable("sense/*", lambda k, p: f"{k}@{clock.tick}".encode())
    agents = [FaultyTransport(bus.transport("mem"), plan, i, clock, counters, default_channel_of, _seq_of,
                              tick_of=_tick_of) for i in range(4)]
    got = {i: [] for i in range(4)}
    for i, tx in enumerate(agents):
        tx.subscribe("event/*", lambda k, p, i=i: got[i].append((clock.tick, k, _seq_of(p))))
    for tick in range(33):
        clock.tick = tick
        for i, tx in enumerate(agents):
            if tick < 30:
                tx.put(f"event/{i}", _payload(tick, tick))
        for tx in agents:
            tx.release_due(tick)
        assert agents[1].get("sense/1") == ([f"sense/1@{tick - 1}".encode()] if tick else [])
    for j in range(4):
        for i in range(4):
            if i == j:
                continue
            arrived = [(t, s) for t, k, s in got[j] if k == f"event/{i}"]
            expected = []
            for s in range(30):
                d = decide(plan, "event", i, j, s, s)
                expected += [(s + d.delay_ticks, s)] * d.deliver_copies
            assert sorted(arrived) == sorted(expected)
    c = counters.to_dict()
    assert c["event"]["published"] == 120 and c["event"]["received"] == 120 * 3
    assert counters.violations() == []
    for tx in agents:
        tx.close()
    world.close()


def test_pull_subscriptions_get_the_same_faults_as_callback_ones():
    """A pull subscription through the fault layer: the same drops, duplicates and held
    messages, released by release_due into the inbox; closing the layer closes it."""
    plan = plan_from_shorthand(["drop event 0.3", "duplicate event 0.2", "delay event 0-2"], seed=3)
    bus = FakeBus()
    clock = Clock()
    counters = FaultCounters()
    rx = FaultyTransport(FakeTransport(bus), plan, 1, clock, counters, default_channel_of, _seq_of, tick_of=_tick_of)
    pushed: list = []
    rx.subscribe("event/*", lambda k, p: pushed.append((clock.tick, k, p)))
    inbox = rx.subscribe_pull("event/*", capacity=1000)
    sender = FakeTransport(bus)
    pulled: list = []
    for tick in range(30):
        clock.tick = tick
        sender.put("event/0", _payload(tick, tick))
        rx.release_due(tick)
        while (item := inbox.try_recv()) is not None:
            pulled.append((tick,) + item)
    assert pulled == pushed and len(pulled) > 0
    c = counters.to_dict()["event"]
    assert c["received"] == 60 and c["dropped"] > 0 and c["duplicated"] > 0 and c["delayed"] > 0
    assert counters.violations() == []
    rx.close()
    assert inbox.recv() is None


def test_a_pull_subscription_no_fault_applies_to_is_the_inner_transports_own():
    """The clock is on no faulted channel: its pull subscription skips the fault layer's
    callback and queue (one thread hand-off, not two); an event's goes through it."""
    from swarm.transport.memory import MemoryBus, MemoryTransport
    plan = plan_from_shorthand(["drop event 0.3"], seed=3)
    inner = MemoryTransport(MemoryBus(), "t")
    rx = FaultyTransport(inner, plan, 1, Clock(), FaultCounters(), default_channel_of, _seq_of, tick_of=_tick_of)
    clock_inbox, event_inbox = rx.subscribe_pull("clock"), rx.subscribe_pull("event/0")
    assert getattr(clock_inbox, "hops", 1) == 1 and event_inbox.hops == 2
    inner.put("clock", b"c")
    assert clock_inbox.try_recv() == ("clock", b"c") and rx.counters.to_dict().get("event", {}).get("received", 0) == 0
    rx.close()
    inner.close()
