"""The zenoh configs shipped in deploy/ parse with the installed zenoh.

zenoh reads its config strictly (an unknown field or message kind is an error), so a
file written for another zenoh version fails here rather than at a site's router.
deploy/prometheus.yml and its rules are checked with promtool in test_monitoring.py.
"""

from __future__ import annotations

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
