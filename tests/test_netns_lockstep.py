"""Several hosts: router and world on one, agents on two others (network namespaces).

The same processes as a local run (`swarm router`, `swarm world`, `swarm agent`),
joined over a bridge; the lockstep trajectory must equal the single-host
reference run, also with 10 % of one host's packets dropped by nftables
(TCP retransmits; lockstep waits), and realtime must run across hosts with
millisecond delay faults.
"""

from __future__ import annotations

import json
import subprocess
import sys
import warnings

import numpy as np
import pytest

from netns import hosts, netns_unavailable, nft_unavailable
from swarm import scenario
from swarm.sim import reference, results

pytestmark = pytest.mark.netns

PORT = 7447


def _run_across(net, tmp_path, tag, scen, sets, mode="lockstep", faults=(), drop_on=None):
    ep = net.endpoint("a", PORT)
    run = f"nn-{tag}"
    out = tmp_path / tag
    extra = [a for s in sets for a in ("--set", s)] + [a for f in faults for a in ("--fault", f)]
    router = net.popen("a", [sys.executable, "-m", "swarm.app", "router", "--listen", ep],
                       stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    net.wait_tcp("a", PORT)
    world = net.popen("a", [sys.executable, "-m", "swarm.app", "world", scen, "--connect", ep, "--run", run,
                            "--out", str(out), "--mode", mode, "--no-recording", *extra],
                      stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        sc = scenario.load(scen, list(sets))
    agents = []
    for i in range(sc.n):
        host = "b" if i < sc.n // 2 else "c"
        agents.append(net.popen(host, [sys.executable, "-m", "swarm.app", "agent", scen, "--id", str(i),
                                       "--connect", ep, "--run", run, "--mode", mode, *extra],
                                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True))
    if drop_on:
        net.drop_packets(drop_on, 0.10)
    try:
        _, err = world.communicate(timeout=600)
        assert world.returncode == 0, err[-2000:]
        for a in agents:
            a.wait(timeout=30)
            assert a.returncode == 0
    finally:
        for p in [router, world, *agents]:
            if p.poll() is None:
                p.kill()
                p.wait(10)
        if drop_on:
            dropped = net.dropped(drop_on)
            net.heal(drop_on)
        else:
            dropped = 0
    return sc, out, dropped


@pytest.fixture
def net():
    reason = netns_unavailable()
    if reason:
        pytest.skip(reason)
    with hosts(["a", "b", "c"]) as n:
        yield n


def test_lockstep_across_three_hosts_equals_single_host(net, tmp_path):
    sets = ["ticks=600"]
    sc, out, _ = _run_across(net, tmp_path, "plain", "paper-complete", sets)
    ref = reference.simulate(sc)
    traj = results.read_trajectory(out)
    s = results.read_summary(out)
    assert s["complete"]
    np.testing.assert_allclose(traj["p"], ref["_arrays"]["p"], rtol=0, atol=1e-9)
    assert s["tau1_per_agent"] == ref["tau1_per_agent"] and s["tau2_per_agent"] == ref["tau2_per_agent"]

    if nft_unavailable():
        pytest.skip(nft_unavailable())
    # TCP retransmits what nftables drops and lockstep waits for it: the same trajectory.
    # (TCP's backoff can hold a segment for several seconds: a phase timeout above it.)
    sc, out2, dropped = _run_across(net, tmp_path, "lossy", "paper-complete",
                                    sets + ["emulator.phase_timeout_s=30"], drop_on="b")
    s2 = results.read_summary(out2)
    assert s2["complete"] and dropped > 0 and sum(s2["agents"]["timeouts"]) == 0
    np.testing.assert_allclose(results.read_trajectory(out2)["p"], ref["_arrays"]["p"], rtol=0, atol=1e-9)


def test_realtime_across_hosts_with_ms_delays(net, tmp_path):
    sc, out, _ = _run_across(net, tmp_path, "rt", "small-triangle", ["ticks=80"], mode="realtime",
                             faults=["delay event 20ms"])
    s = json.loads((out / "summary.json").read_text())
    assert s["complete"] and s["mode"] == "realtime"
    assert 0.5 * s["realtime"]["target_rate_hz"] < s["realtime"]["world_rate_hz"]
    assert s["faults"]["event"]["delayed"] > 0
    traj = results.read_trajectory(out)
    assert traj["triggered"].any() and np.linalg.norm(traj["p"][-1] - traj["p"][0]) > 0
