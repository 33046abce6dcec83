"""Attacks on the secured bus, against real zenoh routers holding the access control `lps up` builds.

Every case prints what it measured (run with ``-s`` to see): time to refusal, messages that got
through. The router is the one ``lps up`` opens (``open_deployment_router``); clients hold the
certificates ``lps secure init`` creates. Loopback only, free ports.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import pytest
import zenoh

from lps.bus import keys
from lps.bus.session import free_tcp_port, loopback_endpoint, open_deployment_router, open_peer, secure_client
from lps.bus.typed import TypedPublisher, decode_sample
from lps.config import DEFAULT_CONFIG, load_deployment
from lps.msg import pb
from lps.security import ensure_credentials, pki
from lps.security.acl import OPERATOR

SETTLE_S = 0.8   # routes form in ~0.1 s on loopback; generous under load


@pytest.fixture(scope="module")
def per_receiver(tmp_path_factory) -> Path:
    """The default deployment with one process per stage and receiver (``layout = "per-receiver"``):
    identities such as ``pose.rx0`` whose grants name one receiver, so rx1's keys are someone else's."""
    cfg = tmp_path_factory.mktemp("per_receiver") / "dep.toml"
    text = DEFAULT_CONFIG.read_text().replace('zenoh_config = "zenoh/peer.json5"',
                                              f'zenoh_config = "{DEFAULT_CONFIG.parent / "zenoh" / "peer.json5"}"')
    cfg.write_text(text.replace("[deployment]\n", '[deployment]\nlayout = "per-receiver"\n', 1))
    return cfg


@pytest.fixture(scope="module")
def creds(tmp_path_factory, per_receiver):
    folder = tmp_path_factory.mktemp("creds")
    ensure_credentials(load_deployment(per_receiver), folder=folder)
    return folder


@pytest.fixture
def secured(creds, per_receiver, monkeypatch):
    """The (per-receiver) default deployment's router (mTLS + ACL) on a free port: (session, endpoint,
    deployment)."""
    monkeypatch.setenv("LPS_CREDENTIALS", str(creds))
    dep = load_deployment(per_receiver)
    endpoint = loopback_endpoint(free_tcp_port(), tls=True)
    router = open_deployment_router(dep, [endpoint])
    yield router, endpoint, dep
    router.close()


def _client(endpoint, identity, creds):
    return open_peer(connect=[endpoint], identity=identity, credentials=creds)


def _collect(session, key):
    got = []
    session.declare_subscriber(key, lambda s: got.append((str(s.key_expr), s.payload.to_bytes())))
    return got


def test_credentials_are_private(creds):
    files = [p for p in Path(creds).iterdir()]
    assert {"ca.pem", "ca.key", "router.main.pem", "pose.rx0.key", "viewer.main.pem"} <= {p.name for p in files}
    for p in files:
        assert p.stat().st_mode & 0o077 == 0, p
    assert Path(creds).stat().st_mode & 0o077 == 0
    assert (Path(creds) / ".gitignore").read_text().strip() == "*"
    assert pki.common_name(Path(creds) / "pose.rx0.pem") == "pose.rx0"


def test_unauthenticated_clients_cannot_connect(secured, creds, tmp_path):
    _, endpoint, _ = secured
    port = endpoint.rsplit(":", 1)[1]
    other_ca = tmp_path / "other"
    pki.ensure_ca(other_ca)
    pki.ensure_identity(other_ca, "viewer.main")      # the right name, signed by another CA
    attempts = {
        "plain tcp": {"connect/endpoints": [f"tcp/127.0.0.1:{port}"]},
        "tls, no client certificate": {"connect/endpoints": [endpoint],
                                       "transport/link/tls": {"root_ca_certificate": str(Path(creds) / "ca.pem")}},
        "tls, certificate of another CA": {"connect/endpoints": [endpoint], "transport/link/tls": {
            "root_ca_certificate": str(Path(creds) / "ca.pem"), "enable_mtls": True,
            "connect_certificate": str(other_ca / "viewer.main.pem"),
            "connect_private_key": str(other_ca / "viewer.main.key")}},
    }
    for what, settings in attempts.items():
        cfg = zenoh.Config()
        cfg.insert_json5("mode", '"client"')
        cfg.insert_json5("scouting/multicast/enabled", "false")
        for k, v in settings.items():
            cfg.insert_json5(k, json.dumps(v))
        t0 = time.monotonic()
        with pytest.raises(zenoh.ZError):
            zenoh.open(cfg)
        print(f"{what}: refused in {(time.monotonic() - t0) * 1e3:.0f} ms")


def test_viewer_credentials_cannot_forge(secured, creds):
    router, endpoint, _ = secured
    # the genuine services' side: a recorder and the router's own subscriber (the launcher's tally)
    recorder = _client(endpoint, "recorder.main", creds)
    at_recorder = _collect(recorder, keys.ALL)
    at_router = _collect(router, keys.ALL)
    viewer = _client(endpoint, "viewer.main", creds)
    at_viewer = _collect(viewer, keys.ALL)
    pose = _client(endpoint, "pose.rx0", creds)
    time.sleep(SETTLE_S)
    forged_cell = pb.CellConfig(cell_id="cell0", family="ls", code_length=1151)
    forged_fix = pb.Fix(method="ml-level", status=pb.FIX_OK)
    t0 = time.monotonic()
    n = 50
    for _ in range(n):
        viewer.put(keys.cell_config("cell0"), forged_cell.SerializeToString(),
                   encoding=zenoh.Encoding("application/protobuf;lps.v1.CellConfig"))
        viewer.put(keys.fix("rx0", "ml-level"), forged_fix.SerializeToString(),
                   encoding=zenoh.Encoding("application/protobuf;lps.v1.Fix"))
        viewer.put(keys.status("pose", "rx0"), b"x")
    # the genuine pose service publishes its fix (positive control: the path works)
    genuine = TypedPublisher(pose, keys.fix("rx0", "ml-level"), pb.Fix, "pose/rx0")
    genuine.wait_for_subscribers(2.0)
    genuine.put(pb.Fix(method="ml-level", status=pb.FIX_OK))
    time.sleep(SETTLE_S)
    print(f"viewer identity: {3 * n} forged puts in {(time.monotonic() - t0) * 1e3:.0f} ms; reached the "
          f"recorder {len(at_recorder) - 1}, the router {len(at_router) - 1}")
    assert [k for k, _ in at_recorder] == [keys.fix("rx0", "ml-level")]
    assert [k for k, _ in at_router] == [keys.fix("rx0", "ml-level")]
    assert any(k == keys.fix("rx0", "ml-level") for k, _ in at_viewer)   # read-only, but reads
    for s in (recorder, viewer, pose):
        s.close()


def test_each_service_publishes_only_its_keys(secured, creds):
    router, endpoint, _ = secured
    at_router = _collect(router, keys.ALL)
    acq = _client(endpoint, "acquisition.rx0", creds)
    corr = _client(endpoint, "correlation.rx0", creds)
    at_corr = _collect(corr, keys.ALL)   # correlation may subscribe to raw/rx0 and the cell only
    time.sleep(SETTLE_S)
    allowed = [keys.raw("rx0"), keys.truth("rx0")]
    denied = [keys.raw("rx1"), keys.fix("rx0", "aoa"), keys.cell_config("cell0"), keys.peaks("rx0"),
              keys.status("pose", "rx0")]
    for k in allowed + denied:
        acq.put(k, b"m")
    corr.put(keys.peaks("rx0"), b"p")
    corr.put(keys.image_points("rx0"), b"forged")
    time.sleep(SETTLE_S)
    got = sorted({k for k, _ in at_router})
    print(f"acquisition.rx0 put {len(allowed + denied)} keys, router got {got}; correlation got "
          f"{sorted({k for k, _ in at_corr})}")
    assert got == sorted(allowed + [keys.peaks("rx0")])
    # a subscription wider than allowed is refused as declared: correlation sees nothing at all
    assert {k for k, _ in at_corr} <= {keys.peaks("rx0"), keys.image_points("rx0")}   # its own puts, locally
    for s in (acq, corr):
        s.close()


def test_queries_and_liveliness(secured, creds):
    """Queries reach only who may answer; replies only who may ask; tokens only their owner's key."""
    router, endpoint, _ = secured
    bc = _client(endpoint, "beacon_control.cell0", creds)
    cell = pb.CellConfig(cell_id="cell0", family="ls", code_length=1151)
    bc.declare_queryable(keys.cell_config("cell0"),
                         lambda q: q.reply(q.key_expr, cell.SerializeToString(),
                                           encoding=zenoh.Encoding("application/protobuf;lps.v1.CellConfig")))
    forger = _client(endpoint, "viewer.main", creds)
    forger.declare_queryable(keys.cell_config("cell0"), lambda q: q.reply(q.key_expr, b"forged"))
    tok = forger.liveliness().declare_token(keys.alive("pose", "rx0"))
    corr = _client(endpoint, "correlation.rx0", creds)
    time.sleep(SETTLE_S)
    replies = [r.ok.payload.to_bytes() for r in corr.get(keys.cell_config("cell0"), timeout=2.0) if r.ok is not None]
    viewer_replies = [r for r in forger.get(keys.cell_config("cell0"), timeout=1.0) if r.ok is not None]
    alive = [r for r in router.liveliness().get(keys.alive("pose", "rx0"), timeout=1.0) if r.ok is not None]
    print(f"correlation's query: {len(replies)} reply; viewer's query: {len(viewer_replies)}; forged token seen: "
          f"{len(alive)}")
    assert replies == [cell.SerializeToString()]
    assert viewer_replies == [] or all(r.ok.payload.to_bytes() == b"forged" for r in viewer_replies)  # its own only
    assert alive == []
    tok.undeclare()
    for s in (bc, forger, corr):
        s.close()


def test_operator_identity_has_full_rights(secured, creds):
    router, endpoint, _ = secured
    at_router = _collect(router, keys.ALL)
    op = _client(endpoint, OPERATOR, creds)
    time.sleep(SETTLE_S)
    op.put(keys.cell_config("cell0"), b"c")
    time.sleep(SETTLE_S)
    assert [k for k, _ in at_router] == [keys.cell_config("cell0")]
    op.close()


def test_secure_client_is_never_a_peer(creds):
    cfg = secure_client(zenoh.Config(), "viewer.main", creds)
    assert json.loads(cfg.get_json("mode")) == "client"
    assert json.loads(cfg.get_json("listen/endpoints")) == []


def test_plain_endpoint_refused_when_secured(creds, monkeypatch):
    from lps.errors import ConfigError

    monkeypatch.setenv("LPS_CREDENTIALS", str(creds))
    with pytest.raises(ConfigError, match="tls/"):
        open_deployment_router(load_deployment(DEFAULT_CONFIG), [loopback_endpoint(free_tcp_port())])


def test_decode_of_delivered_fix(secured, creds):
    """The recorder's identity gets well-formed messages through intact (bytes unchanged by TLS)."""
    _, endpoint, _ = secured
    rec = _client(endpoint, "recorder.main", creds)
    got = []
    rec.declare_subscriber(keys.fix("rx0", "aoa"), lambda s: got.append(decode_sample(s, pb.Fix).msg))
    pose = _client(endpoint, "pose.rx0", creds)
    pub = TypedPublisher(pose, keys.fix("rx0", "aoa"), pb.Fix, "pose/rx0")
    assert pub.wait_for_subscribers(3.0)
    msg = pb.Fix(method="aoa", status=pb.FIX_OK)
    msg.position_m.x = 1.25
    pub.put(msg)
    time.sleep(SETTLE_S)
    assert len(got) == 1 and got[0].position_m.x == 1.25
    for s in (rec, pose):
        s.close()


def test_secure_client_never_plain_tcp(creds):
    cfg = zenoh.Config()
    cfg.insert_json5("connect/endpoints", json.dumps(["tcp/127.0.0.1:7447", "tls/127.0.0.1:7448"]))
    secure_client(cfg, "viewer.main", creds)
    assert json.loads(cfg.get_json("connect/endpoints")) == ["tls/127.0.0.1:7447", "tls/127.0.0.1:7448"]


@pytest.mark.parametrize("mode", ["mtls", "none"])
def test_launcher_says_how_the_bus_is_secured(mode, tmp_path, monkeypatch, capsys):
    """`lps up` announces the security at start; "none" only by explicit choice, with a warning."""
    from lps.launcher.up import Launcher, build_parser

    monkeypatch.setenv("LPS_CREDENTIALS", str(tmp_path / "creds"))
    monkeypatch.delenv("LPS_BUS_SECURITY", raising=False)
    cfg = tmp_path / "dep.toml"
    text = DEFAULT_CONFIG.read_text().replace('zenoh_config = "zenoh/peer.json5"',
                                              f'zenoh_config = "{DEFAULT_CONFIG.parent / "zenoh" / "peer.json5"}"')
    if mode == "none":
        text = text.replace("[bus]", '[bus]\nsecurity = "none"')
    cfg.write_text(text)
    launcher = Launcher(build_parser().parse_args(["--config", str(cfg)]))
    endpoint = launcher.open_bus()
    launcher.session.close()
    err = capsys.readouterr().err
    if mode == "mtls":
        assert endpoint.startswith("tls/") and "bus secured: mTLS + access control" in err
        assert (tmp_path / "creds" / "pose.main.pem").exists()   # the stage process serving every receiver
    else:
        assert endpoint.startswith("tcp/") and "WARNING: bus security is OFF" in err
        assert not (tmp_path / "creds").exists()


def test_a_stage_process_holds_the_grants_of_every_receiver_it_may_be_handed(tmp_path):
    """``layout = "stage"`` (the default): pose/main (or a replica r0, r1) may be handed any receiver by
    rendezvous hashing, so it may publish every receiver's fixes - and nothing else; a per-receiver
    instance keeps its own receiver's keys only."""
    from lps.security.acl import service_grants

    cfg = tmp_path / "two.toml"
    text = DEFAULT_CONFIG.read_text().replace('zenoh_config = "zenoh/peer.json5"',
                                              f'zenoh_config = "{DEFAULT_CONFIG.parent / "zenoh" / "peer.json5"}"')
    rx1 = text[text.index("[receivers.rx0]"):text.index("[acquisition]")].replace("receivers.rx0", "receivers.rx1")
    cfg.write_text(text.replace("[acquisition]", rx1 + "[acquisition]", 1))
    dep = load_deployment(cfg)
    g = service_grants(dep, "pose", "main")
    assert {f"{keys.ROOT}/rx/rx0/fix/*", f"{keys.ROOT}/rx/rx1/fix/*"} <= g.publish
    assert not any("cell" in k or "raw" in k for k in g.publish)
    assert keys.alive("pose", "*") in g.watch
    assert g.publish == service_grants(dep, "pose", "r1").publish
    assert all("rx1" not in k for k in service_grants(dep, "pose", "rx0").publish)
