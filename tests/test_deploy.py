"""Deployment artefacts: compose generator, Dockerfile lint, keys, ACL shape,
router config and lifecycle, CLI.  Fast; no Docker needed (see docker/README.md
for what is and is not validated)."""

from __future__ import annotations

import json
import re
import socket
import stat
import threading
import time
from pathlib import Path

import pytest

from swarm.deploy import acl, compose, keys, router
from swarm.deploy import cli as deploy_cli
from swarm.transport.zenoh_backend import ZENOH_RUNTIME

yaml = pytest.importorskip("yaml")

ROOT = Path(__file__).resolve().parents[1]
DOCKERFILE = ROOT / "docker" / "Dockerfile"


# -- compose -------------------------------------------------------------------

def _services(text: str, secure: bool = False) -> dict:
    doc = yaml.safe_load(text)
    assert set(doc) == {"name", "services", "networks", "volumes"} | ({"secrets"} if secure else set())
    assert doc["networks"] == {"swarm": {}}
    assert doc["volumes"] == {"runs": {}}
    return doc["services"]


@pytest.mark.parametrize("n", [1, 6, 50])
def test_compose_structure(n):
    svc = _services(compose.compose_yaml(n, scenario="paper-complete", run="r1"))
    agents = [f"agent-{i}" for i in range(n)]
    assert sorted(svc) == sorted(["router", "world", *agents])

    r = svc["router"]
    assert r["command"] == ["router", "--listen", "tcp/0.0.0.0:7447"]
    assert r["ports"] == ["127.0.0.1:7447:7447"], "published on this host only by default"
    assert "depends_on" not in r
    assert r["healthcheck"]["test"][0] == "CMD"

    w = svc["world"]
    assert w["command"] == ["world", "paper-complete", "--connect", "tcp/router:7447",
                            "--run", "r1", "--out", "/runs/r1"]
    assert w["volumes"] == ["runs:/runs"]

    ids = []
    for name in agents:
        cmd = svc[name]["command"]
        assert cmd[:2] == ["agent", "paper-complete"]
        assert cmd[2] == "--id"
        ids.append(int(cmd[3]))
        assert cmd[4:] == ["--connect", "tcp/router:7447", "--run", "r1"]
        assert f"agent-{cmd[3]}" == name
    assert sorted(ids) == list(range(n)), "every agent id exactly once"

    for name, s in svc.items():
        target = "world" if name == "world" else "lean"
        # built from this tree, never pulled: a bare image name would resolve to
        # an unrelated public image
        assert s["build"] == {"context": "..", "dockerfile": "docker/Dockerfile", "target": target}
        assert s["image"] == f"swarm:{target}"
        assert s["pull_policy"] == "build"
        assert "environment" not in s, "the image's environment (no compact runtime for the world)"
        assert s["networks"] == ["swarm"]
        if name != "router":
            assert s["depends_on"] == {"router": {"condition": "service_healthy"}}
            assert "ports" not in s, f"{name} must not publish host ports"


def test_compose_build_context_is_the_tree():
    """``context: ..`` from docker/ is the repository root, where the Dockerfile's path is."""
    assert ((ROOT / "docker" / "..") / "docker" / "Dockerfile").is_file()


@pytest.mark.parametrize("publish, ports", [("0.0.0.0", ["0.0.0.0:7447:7447"]), (None, None)])
def test_compose_publish(publish, ports):
    r = _services(compose.compose_yaml(2, publish=publish))["router"]
    assert r.get("ports") == ports


def test_committed_compose_is_generated():
    committed = (ROOT / "docker" / "compose.yaml").read_text()
    assert committed == compose.compose_yaml(6), \
        "regenerate with: swarm compose 6 > docker/compose.yaml"


def test_compose_secure_uses_secrets_each_process_only_its_own():
    text = compose.compose_yaml(3, secure=True)
    svc = _services(text, secure=True)
    doc = yaml.safe_load(text)
    assert doc["secrets"] == {
        "router-users": {"file": "./keys/router/users.txt"},
        "router-acl": {"file": "./keys/router/acl.json"},
        **{u: {"file": f"./keys/{u}.json"} for u in ("world", "agent-0", "agent-1", "agent-2")}}
    r = svc["router"]
    assert r["command"][-2:] == ["--secure-dir", "/run/secrets/router"]
    assert r["secrets"] == [{"source": "router-users", "target": "/run/secrets/router/users.txt"},
                            {"source": "router-acl", "target": "/run/secrets/router/acl.json"}]
    for name in ["world", "agent-0", "agent-1", "agent-2"]:
        s = svc[name]
        i = s["command"].index("--credentials")
        assert s["command"][i + 1] == compose.SECRETS_IN_CONTAINER
        assert s["secrets"] == [{"source": name, "target": compose.SECRETS_IN_CONTAINER}]
        assert not any("keys" in v for v in s.get("volumes", [])), "no bind-mounted credentials"


@pytest.mark.parametrize("kwargs, match", [
    ({"n_agents": 0}, "n_agents"), ({"n_agents": True}, "n_agents"),
    ({"n_agents": 2, "run": "a/b"}, "run"), ({"n_agents": 2, "run": ""}, "run"),
    ({"n_agents": 2, "scenario": "x y"}, "scenario"), ({"n_agents": 2, "image": ""}, "image"),
    ({"n_agents": 2, "image": "swarm:latest"}, "image"), ({"n_agents": 2, "publish": "host"}, "publish"),
])
def test_compose_rejects_bad_values(kwargs, match):
    with pytest.raises(ValueError, match=match):
        compose.compose_yaml(**kwargs)


# -- Dockerfile (lint level) ---------------------------------------------------

def _stages(text: str) -> list[dict]:
    """Split a Dockerfile into stages: {'from': ..., 'name': ..., 'lines': [...]}."""
    logical = re.sub(r"\\\n", " ", text)
    stages: list[dict] = []
    for line in logical.splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        m = re.match(r"FROM\s+(\S+)(?:\s+AS\s+(\S+))?", line, re.I)
        if m:
            stages.append({"from": m.group(1), "name": m.group(2), "lines": []})
        elif stages:
            stages[-1]["lines"].append(line)
    return stages


def test_dockerfile_lint():
    text = DOCKERFILE.read_text()
    assert re.search(r"ARG BASE=python:3\.12-slim", text)
    stages = {st["name"]: st for st in _stages(text)}
    assert {"build-lean", "build-world", "lean", "world"} <= set(stages)
    assert _stages(text)[-1]["name"] == "lean", "a build without --target gives the lean image"
    lean_deps = " ".join(stages["build-lean"]["lines"])
    world_deps = " ".join(stages["build-world"]["lines"])
    assert "pip install -q . " in lean_deps, "the lean image installs no extra"
    assert "'.[viz]'" in world_deps
    for name in ("lean", "world"):
        final_text = "\n".join(stages[name]["lines"])
        # the builder's virtual environment only: no sources, wheels or compilers
        assert f"COPY --from=build-{name} /opt/swarm /opt/swarm" in final_text
        assert not re.search(r"^COPY\s+\.\s", final_text, re.M)
        users = [ln.split(None, 1)[1] for ln in stages[name]["lines"] if ln.upper().startswith("USER ")]
        assert users and users[-1].split(":")[0] not in ("root", "0"), "non-root user"
    runtime = "\n".join(stages["runtime-base"]["lines"])
    assert not re.search(r"apt-get\s+install", runtime), runtime
    assert 'ENTRYPOINT ["swarm"]' in stages["runtime-base"]["lines"]
    # the world's direct callbacks stall on the compact runtime; agents apply it themselves
    assert "ZENOH_RUNTIME=" not in runtime.replace("SWARM_ZENOH_RUNTIME=", "")


def test_dockerignore_is_an_allowlist():
    lines = [ln for ln in (ROOT / ".dockerignore").read_text().splitlines()
             if ln and not ln.startswith("#")]
    assert lines[0] == "*", "everything is left out unless named"
    allowed = {ln[1:] for ln in lines if ln.startswith("!")}
    assert allowed == {"pyproject.toml", "README.md", "LICENSE", "swarm", "agents", "world", "viz",
                       "docker/slim-venv.sh"}


# -- keys ----------------------------------------------------------------------

def test_keys_layout_and_modes(tmp_path):
    creds = keys.write_keys(tmp_path / "k", 3, run="r9")
    root = tmp_path / "k"
    assert sorted(creds) == sorted(["world", "viewer", "injector", "agent-0", "agent-1", "agent-2"])
    files = sorted(p.relative_to(root).as_posix() for p in root.rglob("*") if p.is_file())
    assert files == sorted(["router/users.txt", "router/acl.json", "router/router.json5",
                            "world.json", "viewer.json", "injector.json", "agent-0.json", "agent-1.json",
                            "agent-2.json"])
    for p in root.rglob("*"):
        mode = stat.S_IMODE(p.stat().st_mode)
        assert mode == (0o700 if p.is_dir() else 0o600), (p, oct(mode))
    d = keys.read_dictionary(root / "router" / "users.txt")
    assert d == {u: c.password for u, c in creds.items()}
    assert len(set(d.values())) == len(d) and min(map(len, d.values())) >= 40
    c = keys.load_credentials(root / "agent-1.json")
    assert c == keys.Credentials("agent-1", creds["agent-1"].password, "r9")
    assert json.loads((root / "router" / "acl.json").read_text()) == acl.acl_config("r9", 3)


def test_keys_refuses_to_overwrite(tmp_path):
    first = keys.write_keys(tmp_path, 1)
    with pytest.raises(FileExistsError):
        keys.write_keys(tmp_path, 1)
    second = keys.write_keys(tmp_path, 1, overwrite=True)
    assert first["world"].password != second["world"].password


def test_load_credentials_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.json"):
        keys.load_credentials(tmp_path / "nope.json")
    bad = tmp_path / "bad.json"
    bad.write_text('{"v": 1, "user": "x"}')
    with pytest.raises(ValueError, match="password"):
        keys.load_credentials(bad)


# -- ACL shape -------------------------------------------------------------------

def _grants(access: dict) -> list[tuple[str, str, str, str]]:
    """(subject, flow, message, key) for every allow in the config."""
    rules = {r["id"]: r for r in access["rules"]}
    out = []
    for p in access["policies"]:
        for rid in p["rules"]:
            r = rules[rid]
            assert r["permission"] == "allow"
            for s in p["subjects"]:
                out += [(s, f, m, k) for f in r["flows"] for m in r["messages"]
                        for k in r["key_exprs"]]
    return out


def test_acl_shape():
    a = acl.acl_config("r", 3)
    assert a["enabled"] is True and a["default_permission"] == "deny"
    assert {s["id"]: s["usernames"] for s in a["subjects"]} == {
        u: [u] for u in ["world", "viewer", "injector", "agent-0", "agent-1", "agent-2"]}
    g = _grants(a)
    p = "swarm/r/"
    puts = {(s, k) for s, f, m, k in g if (f, m) == ("ingress", "put")}
    assert puts == {("world", p + "clock"), ("world", p + "state"),
                    *((f"agent-{i}", p + f"{kind}/{i}") for i in range(3)
                      for kind in ("event", "ready", "cmd", "stats"))}
    listens = {(s, k) for s, f, m, k in g if (f, m) == ("ingress", "declare_subscriber")}
    assert ("world", p + "stats/*") in listens          # the agents' end-of-run reports reach the world
    queries = {(s, k) for s, f, m, k in g if (f, m) == ("ingress", "query")}
    assert queries == {("world", p + "faults/tick"), *((f"agent-{i}", p + f"sense/{i}") for i in range(3))}
    answers = {(s, k) for s, f, m, k in g if m in ("declare_queryable",) or
               (f, m) == ("ingress", "reply")}
    assert answers == {("world", p + "sense/*"), ("injector", p + "faults/tick")}   # (the injector: process faults)
    tokens = {(s, k) for s, f, m, k in g if (f, m) == ("ingress", "liveliness_token")}
    assert tokens == {("world", p + "alive/world"),
                      *((f"agent-{i}", p + f"alive/{i}") for i in range(3))}
    viewer = {(f, m, k) for s, f, m, k in g if s == "viewer"}
    assert ("egress", "put", p + "state") in viewer
    assert not [x for x in viewer if x[0] == "ingress" and x[1] in ("put", "query")]
    assert all(k.startswith(p) for *_, k in g), "every key inside the run"


@pytest.mark.parametrize("run, n, match", [("r", 0, "n_agents"), ("r", "2", "n_agents"),
                                           ("a/b", 1, "run"), ("x*", 1, "run"), ("", 1, "run")])
def test_acl_rejects_bad_values(run, n, match):
    with pytest.raises(ValueError, match=match):
        acl.acl_config(run, n)


def test_subscriber_patterns():
    assert acl.subscriber_patterns(["a/event/3", "a/clock"]) == ["a/clock", "a/event/*",
                                                                  "a/event/3"]


# -- router --------------------------------------------------------------------

@pytest.mark.parametrize("ep", ["tcp/0.0.0.0:7447", "tcp/[::]:7447", "udp/host-1:1",
                                "tcp/10.0.0.1:0#iface=eth0", "unixsock-stream//tmp/z.sock"])
def test_check_endpoint_accepts(ep):
    assert router.check_endpoint(ep) == ep


@pytest.mark.parametrize("ep", ["7447", "tcp/0.0.0.0", "http/x:1", "tcp/x:70000", "", None])
def test_check_endpoint_rejects(ep):
    with pytest.raises(ValueError, match="bad endpoint"):
        router.check_endpoint(ep)


def test_router_config_errors(tmp_path):
    with pytest.raises(ValueError, match="at least one"):
        router.router_zenoh_config([])
    with pytest.raises(ValueError, match="secure_dir"):
        router.router_zenoh_config(["tcp/127.0.0.1:0"], run="r", n_agents=1)
    keys.write_keys(tmp_path, 1)
    with pytest.raises(ValueError, match="both"):
        router.router_zenoh_config(["tcp/127.0.0.1:0"], secure_dir=tmp_path / "router", run="r")
    with pytest.raises(FileNotFoundError, match="acl.json"):
        (tmp_path / "router" / "acl.json").unlink()
        router.router_zenoh_config(["tcp/127.0.0.1:0"], secure_dir=tmp_path / "router")


def test_prepare_router_runtime():
    env = {"ZENOH_RUNTIME": ZENOH_RUNTIME}
    assert router.prepare_router_runtime(env) is None and env == {}
    env = {"ZENOH_RUNTIME": ZENOH_RUNTIME,
           router.ROUTER_RUNTIME_ENV: "(app: (worker_threads: 2))"}
    assert router.prepare_router_runtime(env) == "(app: (worker_threads: 2))"
    assert env["ZENOH_RUNTIME"] == "(app: (worker_threads: 2))"


def test_config_files_load():
    import zenoh
    for name in ("router.json5", "client.json5", "router-secure.json5", "client-secure.json5"):
        cfg = zenoh.Config.from_file(router.config_path(name))
        assert json.loads(cfg.get_json("mode")) == ("router" if "router" in name else "client")
        assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False


def test_router_configs_carry_the_protocols_rate_limits(tmp_path):
    """Every router config (the packaged ones, the one `swarm keys` writes, the one
    `swarm router` builds) limits each link's puts on clock, cmd, event and ready
    to the protocol's RATE_LIMITS; the world's own router session gets them too."""
    import zenoh
    from swarm.protocol.integrity import RATE_LIMITS
    from swarm.transport.zenoh_backend import downsampling_config
    want = acl.router_limits()
    assert {r["key_expr"] for r in want[0]["rules"]} == {"swarm/*/" + k for k in RATE_LIMITS}
    keys.write_keys(tmp_path, 1)
    cfgs = [zenoh.Config.from_file(router.config_path(n)) for n in ("router.json5", "router-secure.json5")]
    cfgs += [zenoh.Config.from_file(tmp_path / "router" / "router.json5"),
             router.router_zenoh_config(["tcp/127.0.0.1:0"]),
             router.router_zenoh_config(["tcp/127.0.0.1:0"], secure_dir=tmp_path / "router", run="compose",
                                        n_agents=1)]
    for cfg in cfgs:
        got = [{k: v for k, v in d.items() if v is not None} for d in json.loads(cfg.get_json("downsampling"))]
        assert got == want
    one = downsampling_config("swarm/r1/", {"cmd/*": 10})
    assert one[0]["rules"] == [{"key_expr": "swarm/r1/cmd/*", "freq": 10.0}] and one[0]["flows"] == ["ingress"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_listening(port: int, thread: threading.Thread) -> None:
    deadline = time.monotonic() + 15
    while True:
        try:
            socket.create_connection(("127.0.0.1", port), 0.2).close()
            return
        except OSError:
            assert thread.is_alive(), "router thread died"
            assert time.monotonic() < deadline, "router did not listen"
            time.sleep(0.05)


@pytest.mark.parametrize("secure", [False, True])
def test_run_router_starts_and_stops(tmp_path, secure):
    """The router listens, and returns promptly once stop_event is set (the
    secure variant also proves the generated ACL is accepted by zenoh)."""
    if secure:
        keys.write_keys(tmp_path, 2, run="t")
    port = _free_port()
    stop = threading.Event()
    errors: list[BaseException] = []

    def target():
        try:
            router.run_router([f"tcp/127.0.0.1:{port}"], stop_event=stop,
                              secure_dir=tmp_path / "router" if secure else None)
        except BaseException as e:  # noqa: BLE001
            errors.append(e)

    t = threading.Thread(target=target, daemon=True)
    t.start()
    try:
        _wait_listening(port, t)
    finally:
        stop.set()
        t.join(10)
    assert not t.is_alive() and not errors, errors


def test_secure_template_and_generated_config_open(tmp_path):
    """router-secure.json5 (empty rules) and the router.json5 that `swarm keys`
    writes are accepted by a Python router session."""
    import zenoh
    keys.write_keys(tmp_path, 1)
    for cfg in (zenoh.Config.from_file(router.config_path("router-secure.json5")),
                zenoh.Config.from_file(tmp_path / "router" / "router.json5")):
        cfg.insert_json5("transport/auth/usrpwd/dictionary_file",
                         json.dumps(str(tmp_path / "router" / "users.txt")))
        cfg.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{_free_port()}"]))
        s = zenoh.open(cfg)
        s.close()


# -- CLI -------------------------------------------------------------------------

def test_cli_compose_and_keys(tmp_path, capsys):
    assert deploy_cli.main(["compose", "2", "--run", "x"]) == 0
    assert capsys.readouterr().out == compose.compose_yaml(2, run="x")
    assert deploy_cli.main(["keys", str(tmp_path / "k"), "--agents", "2", "--run", "x"]) == 0
    assert (tmp_path / "k" / "agent-1.json").is_file()
    assert deploy_cli.main(["keys", str(tmp_path / "k"), "--agents", "2"]) == 2  # exists
    with pytest.raises(SystemExit):
        deploy_cli.main(["compose", "0"])


def test_main_cli_has_deploy_commands():
    from swarm.app import cli
    parser = cli.build_parser()
    for argv in (["router", "--listen", "tcp/0.0.0.0:7447"], ["keys", "d", "--agents", "1"],
                 ["compose", "3"]):
        args = parser.parse_args(argv)
        assert callable(args.func), argv
