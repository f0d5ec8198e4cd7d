"""The process graph (``cobotguard.graph``) against what is derived from it: keys.TABLE, docker-compose.yml."""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest
import yaml
from cobotguard import graph
from cobotguard.interface.keys import TABLE

ROOT = Path(__file__).resolve().parents[1]
ATTRS = {row[0] for row in TABLE}


def _names(cell: str) -> set[str]:
    return {x.strip() for x in re.split(r",| / ", cell) if x.strip()}


def test_graph_is_well_formed():
    names = [n.name for n in graph.NODES]
    assert len(set(names)) == len(names)
    assert graph.NODES[0].router and sum(n.router for n in graph.NODES) == 1  # launch starts it first
    for n in graph.NODES:
        unknown = (set(n.reads) - {graph.EVERYTHING} | set(n.writes)) - ATTRS
        assert not unknown, f"{n.name}: {unknown} are not keys.TABLE attributes"
        assert not set(n.writes) & set(graph.COMMON_WRITES), n.name
    assert {"router", "sim", "ik", "dashboard", "recorder"} <= {n.name for n in graph.available_nodes()}


@pytest.mark.parametrize("column", [4, 5], ids=["producer", "consumers"])
def test_key_table_names_the_graph_writers_and_readers(column):
    """keys.TABLE's producer and consumer columns say exactly what the graph says."""
    node_names = {n.name for n in graph.NODES}
    for row in TABLE:
        attr, cell = row[0], row[column]
        names = _names(cell)
        assert names <= node_names | set(graph.OUTSIDE), f"{attr}: unknown {names - node_names - set(graph.OUTSIDE)}"
        listed = node_names if "every service" in names else names & node_names
        expected = graph.writers(attr) if column == 4 else graph.readers(attr)
        assert listed == set(expected), f"keys.TABLE {attr} {'producer' if column == 4 else 'consumers'}: " \
                                        f"{sorted(listed)} but the graph says {sorted(expected)}"


def test_every_key_has_a_producer_and_a_consumer():
    for attr in ATTRS:
        assert graph.writers(attr) or attr in {"goal", "mode", "tool", "stop", "scenario"}, attr
    for attr in ATTRS - {"alive", "events"}:
        row = next(r for r in TABLE if r[0] == attr)
        assert graph.readers(attr) or "any client" in row[5], attr


def test_compose_file_is_generated_from_the_graph():
    assert (ROOT / "docker-compose.yml").read_text() == graph.compose_yaml(), \
        "docker-compose.yml is stale: python -m cobotguard.graph --write"
    assert graph.main(["--check"]) == 0


def _services(text: str) -> dict:
    return yaml.safe_load(text)["services"]  # PyYAML resolves the anchors and `<<` merge keys like compose


def test_compose_services_follow_the_graph():
    services = _services(graph.compose_yaml())
    composed = [n for n in graph.available_nodes() if n.compose]  # the fake controller is a local set-up only
    assert set(services) == {n.name for n in composed} and "fake_indy7" not in services
    for n in composed:
        s = services[n.name]
        assert s["healthcheck"]["test"] == ["CMD", *n.health_check]
        assert s["image"] == f"cobotguard:{n.image}" and s["build"]["target"] == n.image
        assert s["restart"] == "unless-stopped" and s.get("profiles", []) == ([n.profile] if n.profile else [])
        env = graph.environment(n, "tcp/127.0.0.1:7447" if n.router else "tcp/router:7447", "tcp/0.0.0.0:0",
                                router_listen="tcp/0.0.0.0:7447")
        assert {k: s["environment"][k] for k in env} == env
        command = s["command"] if isinstance(s["command"], list) else s["command"].split()
        assert command[0] == n.name and command[1:len(n.compose_args) + 1] == list(n.compose_args)
        assert ("depends_on" in s) != n.router


def test_a_planned_node_becomes_a_gpu_service_once_its_module_exists():
    """Adding perception or policy is one place: its module. The generated block then runs it on the GPU profile."""
    everything = graph.compose_yaml(exists=lambda n: True)
    services = _services(everything)
    for n in graph.NODES:
        if n.profile == "gpu":
            s = services[n.name]
            assert s["profiles"] == ["gpu"] and s["image"] == "cobotguard:learn" and s["build"]["target"] == "learn"
            assert s["deploy"]["resources"]["reservations"]["devices"][0]["capabilities"] == ["gpu"]
            assert s["healthcheck"]["test"] == ["CMD", *n.health_check]
    for n in graph.NODES:
        if not n.available():
            assert f"services/{n.name}/main.py exists" in graph.compose_yaml()


@pytest.mark.skipif(shutil.which("docker-compose") is None, reason="docker-compose (1.29) is not installed")
def test_docker_compose_accepts_the_generated_files(tmp_path):
    """Both the file of today and the one with every planned node pass `docker-compose config`."""
    for name, text in (("now", graph.compose_yaml()), ("all", graph.compose_yaml(exists=lambda n: True))):
        d = tmp_path / name
        d.mkdir()
        (d / "docker-compose.yml").write_text(text)
        r = subprocess.run(["docker-compose", "--profile", "gpu", "config", "-q"], cwd=d, capture_output=True,
                           text=True, timeout=60)
        assert r.returncode == 0, f"{name}: {r.stderr}"


def test_launch_skips_a_node_whose_model_file_is_missing(tmp_path, monkeypatch):
    """make demo runs before models/perception.pt and models/policy.pt exist: launch leaves perception and the
    policy out and says which file; the ik runs --controller ours only when both start."""
    from cobotguard.launch import launch_args, nodes_to_start

    for name in ("perception", "policy"):
        node = graph.by_name(name)
        assert node.requires == (f"models/{name}.pt",) and node.available()
    monkeypatch.chdir(tmp_path)
    nodes, skipped = nodes_to_start()
    names = [n.name for n in nodes]
    assert "perception" not in names and "policy" not in names and {"router", "sim", "ik"} <= set(names)
    assert [line.split(" skipped: ")[1].split(" does not")[0] for line in skipped] == \
        ["models/perception.pt", "models/policy.pt"]
    assert launch_args(nodes) == {}  # the nominal controller
    (tmp_path / "models").mkdir()
    (tmp_path / "models" / "perception.pt").write_bytes(b"")
    nodes, skipped = nodes_to_start(["ik"])
    assert not skipped and [n.name for n in nodes] == ["router", "ik"]
    assert [n.name for n in nodes_to_start(["perception"])[0]] == ["router", "perception"]
    nodes, skipped = nodes_to_start()
    assert "perception" in [n.name for n in nodes] and len(skipped) == 1 and launch_args(nodes) == {}
    (tmp_path / "models" / "policy.pt").write_bytes(b"")
    nodes, skipped = nodes_to_start()
    assert not skipped and {"perception", "policy", "ik"} <= {n.name for n in nodes}
    assert launch_args(nodes) == {"ik": ["--controller", "ours"]}
    assert launch_args(nodes_to_start(["ik", "policy"])[0]) == {}  # ours would hold forever without perception


def test_environment_per_role():
    router, sim = graph.by_name("router"), graph.by_name("sim")
    assert graph.environment(router, "tcp/127.0.0.1:7000", "tcp/127.0.0.1:0") == {
        "COBOTGUARD_ZENOH_LISTEN": "tcp/127.0.0.1:7000", "COBOTGUARD_ZENOH_CONNECT": "tcp/127.0.0.1:7000"}
    assert graph.environment(sim, "tcp/127.0.0.1:7000", "tcp/127.0.0.1:0") == {
        "COBOTGUARD_ZENOH_CONNECT": "tcp/127.0.0.1:7000", "COBOTGUARD_ZENOH_LISTEN": "tcp/127.0.0.1:0"}
    with pytest.raises(KeyError, match="no node"):
        graph.by_name("bridge")


def test_cli_commands_are_the_graph_nodes_that_exist(capsys):
    from cobotguard import cli

    assert cli.main(["--help"]) == 0
    usage = capsys.readouterr().out
    for n in graph.NODES:
        assert cli.COMMANDS[n.name][0] == n.command
        assert (f"  {n.name} " in usage) == n.available(), n.name
    for n in graph.NODES:
        if not n.available():
            assert cli.main([n.name]) == 2
            assert f"services/{n.name}/main.py does not exist yet" in capsys.readouterr().err


def test_launch_chooses_a_baseline_controller_and_leaves_the_learned_stack_out():
    from cobotguard.launch import choose_controller

    nodes = list(graph.NODES)
    same, args = choose_controller(nodes, None, None)
    assert same == nodes and args == []  # the graph's default: ours once perception and the policy start
    kept, args = choose_controller(nodes, "apf", "hull")
    assert args == ["--controller", "apf", "--perception", "hull"]
    assert {"perception", "policy"}.isdisjoint(n.name for n in kept) and "ik" in [n.name for n in kept]
    kept, _ = choose_controller(nodes, "apf", None, only=["sim", "ik", "perception"])
    assert "perception" in [n.name for n in kept]  # named in --only: started anyway
    assert choose_controller(nodes, "ours", None)[0] == nodes
    for controller, perception in (("nope", None), ("nominal", "hull"), (None, "hull")):
        with pytest.raises(ValueError):
            choose_controller(nodes, controller, perception)
