"""The zenoh configs shipped in deploy/ parse with the installed zenoh.

zenoh reads its config strictly (an unknown field or message kind is an error), so a
file written for another zenoh version fails here rather than at a site's router.
deploy/prometheus.yml and its rules are checked with promtool in test_monitoring.py.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest
import zenoh

from services.bus import BusConfig, read_zenoh_config

DEPLOY = Path(__file__).resolve().parents[1] / "deploy"
SHIPPED = sorted(DEPLOY.glob("**/*.json5"))


def test_deploy_ships_the_router_configs_and_one_tls_client_config_per_role():
    names = {str(path.relative_to(DEPLOY)) for path in SHIPPED}
    assert {"zenoh-router.json5", "zenoh-router-tls.json5"} <= names
    roles = {"learner", "broker", "actor", "demonstrator", "station", "observer"}
    assert {f"zenoh-client-tls/{role}.json5" for role in roles} <= names


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: str(p.relative_to(DEPLOY)))
def test_a_shipped_config_parses_with_the_installed_zenoh(path: Path):
    config = zenoh.Config.from_file(str(path))
    if "client" in path.name or path.parent.name == "zenoh-client-tls":
        # A client file goes under a service's own settings, as --zenoh-config does it.
        merged = BusConfig(mode="client", connect=["tls/127.0.0.1:7448"], file=path).to_zenoh()
        assert merged.get_json("mode") == '"client"'
        assert merged.get_json("transport/link/tls/enable_mtls") == "true"
    else:
        assert config.get_json("mode") == '"router"'


def test_zenoh_refuses_what_it_does_not_know(tmp_path: Path):
    """The check above can fail: zenoh 0.x's ACL message name is refused by 1.x."""
    old = tmp_path / "old.json5"
    old.write_text(
        '{ access_control: { enabled: true, rules: [{ id: "r", messages: '
        '["declare_liveliness_token"], flows: ["ingress"], permission: "allow", '
        'key_exprs: ["early/**"] }] } }'
    )
    with pytest.raises(ValueError, match="declare_liveliness_token"):
        read_zenoh_config(old)


def test_a_file_s_settings_stand_under_the_command_s(tmp_path: Path):
    path = tmp_path / "site.json5"
    path.write_text(
        '{ mode: "router", connect: { endpoints: ["tcp/10.0.0.1:7447"] }, '
        'listen: { endpoints: ["tcp/0.0.0.0:7450"] }, '
        "transport: { unicast: { open_timeout: 1234 } } }"
    )
    from_file = BusConfig(mode="peer", file=path).to_zenoh()
    assert from_file.get_json("mode") == '"peer"'  # the command's mode wins
    assert from_file.get_json("connect/endpoints") == '["tcp/10.0.0.1:7447"]'
    assert from_file.get_json("listen/endpoints") == '["tcp/0.0.0.0:7450"]'
    assert from_file.get_json("transport/unicast/open_timeout") == "1234"
    given = BusConfig(mode="client", connect=["tcp/127.0.0.1:1"], file=path).to_zenoh()
    assert given.get_json("connect/endpoints") == '["tcp/127.0.0.1:1"]'
    assert given.get_json("listen/endpoints") == "[]"  # a client never listens


VENV_RAY = "~/early/.venv/bin/ray"


def test_the_ray_cluster_file_validates_and_starts_ray_as_ray_s_local_defaults_do():
    """Ray's own checks pass, and its start commands are Ray's local-cluster defaults with
    Ray called from the venv (``ray`` alone is not on PATH over ssh)."""
    import ray
    import yaml
    from ray.autoscaler._private.util import prepare_config, validate_config

    cluster = yaml.safe_load((DEPLOY / "ray-cluster.yaml").read_text())
    validate_config(prepare_config(dict(cluster)))
    defaults = Path(ray.__file__).parent / "autoscaler" / "local" / "defaults.yaml"
    expected = yaml.safe_load(defaults.read_text())
    for key in ("head_start_ray_commands", "worker_start_ray_commands"):
        commands = cluster[key]
        assert [c.replace(VENV_RAY, "ray") for c in commands] == expected[key]
        assert all(c.count(VENV_RAY) == c.count("ray ") for c in commands)


def test_every_early_command_the_ray_cluster_file_names_takes_the_options_it_gives():
    import typer

    from services.cli import app

    text = (DEPLOY / "ray-cluster.yaml").read_text().replace("\\\n#", "")
    named = re.findall(r"\.venv/bin/early (\w+)((?: +--[\w-]+(?: +[^-\s]\S*)?)*)", text)
    assert {name for name, _ in named} == {"train", "experiment"}
    root = typer.main.get_command(app)
    for name, args in named:
        command = root.get_command(None, name)  # type: ignore[attr-defined]
        assert command is not None, name
        known = {opt for param in command.params for opt in param.opts}
        assert set(re.findall(r"--[\w-]+", args)) <= known, name
