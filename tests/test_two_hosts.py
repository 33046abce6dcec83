"""Two hosts (deploy/two-hosts/): two zenoh routers on loopback ports linked by mTLS, each holding its
host's access control; the privacy mode enforced by the receiver host's router.

Real routers (the ones `lps up` opens for each file), real clients with the certificates
`lps secure init` creates; only the ports are changed to free ones.
"""

from __future__ import annotations

import time

import pytest
import zenoh

from lps.bus import keys
from lps.bus.session import free_tcp_port, loopback_endpoint, open_deployment_router, open_peer
from lps.bus.typed import TypedPublisher
from lps.config import REPO_ROOT, load_deployment
from lps.msg import pb
from lps.security import ensure_credentials
from lps.security.acl import OPERATOR

TWO = REPO_ROOT / "deploy" / "two-hosts"


def _hosts(creds, privacy: bool):
    rx = load_deployment(TWO / "rx-host.toml")
    site = load_deployment(TWO / "site-host.toml")
    ep_rx = loopback_endpoint(free_tcp_port(), tls=True)
    ep_site = loopback_endpoint(free_tcp_port(), tls=True)
    rx.data["bus"].update(listen=[ep_rx], credentials=str(creds))
    site.data["bus"].update(listen=[ep_site], connect=[ep_rx], credentials=str(creds))
    rx.data["privacy"]["pose_leaves_host"] = not privacy
    for dep in (rx, site):
        ensure_credentials(dep)
    return rx, site, ep_rx, ep_site


def _wait(pred, timeout_s=5.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and not pred():
        time.sleep(0.02)
    return pred()


@pytest.mark.parametrize("privacy", [False, True], ids=["pose-leaves-host", "privacy"])
def test_two_routers_mtls(tmp_path, monkeypatch, privacy):
    monkeypatch.delenv("LPS_CREDENTIALS", raising=False)
    creds = tmp_path / "creds"
    rx, site, ep_rx, ep_site = _hosts(creds, privacy)
    r_rx = open_deployment_router(rx, rx.data["bus"]["listen"])
    r_site = open_deployment_router(site, site.data["bus"]["listen"])
    clients = []

    def client(ep, ident):
        s = open_peer(connect=[ep], identity=ident, credentials=creds)
        clients.append(s)
        return s

    try:
        # site host: beacon control answers the cell configuration; the operator (every right on its
        # own router) and the recorder listen to everything
        bc = client(ep_site, "beacon_control.cell0")
        cell = pb.CellConfig(cell_id="cell0", family="ls", code_length=1151)
        bc.declare_queryable(keys.cell_config("cell0"), lambda q: q.reply(
            q.key_expr, cell.SerializeToString(), encoding=zenoh.Encoding("application/protobuf;lps.v1.CellConfig")))
        cell_pub = TypedPublisher(bc, keys.cell_config("cell0"), pb.CellConfig, "beacon_control/cell0")
        at_site = []
        for ident in (OPERATOR, "recorder.main"):
            client(ep_site, ident).declare_subscriber(keys.ALL, lambda s: at_site.append(str(s.key_expr)))
        # receiver host: the chain's ends
        pose = client(ep_rx, "pose.rx0")
        at_pose = []
        pose.declare_subscriber(keys.cell_config("cell0"), lambda s: at_pose.append(str(s.key_expr)))
        acq = client(ep_rx, "acquisition.rx0")
        # the routers link (site connects to rx): wait for the cell query to cross
        t0 = time.monotonic()
        assert _wait(lambda: any(r.ok is not None for r in acq.get(keys.cell_config("cell0"), timeout=0.5)), 15.0)
        t_link = time.monotonic() - t0
        cell_pub.wait_for_subscribers(3.0)
        cell_pub.put(pb.CellConfig(cell_id="cell0", family="ls", code_length=1151))
        fix_pub = TypedPublisher(pose, keys.fix("rx0", "ml-level"), pb.Fix, "pose/rx0")
        pose_status = TypedPublisher(pose, keys.status("pose", "rx0"), pb.ServiceStatus, "pose/rx0")
        raw_pub = TypedPublisher(acq, keys.raw("rx0"), pb.RawFrame, "acquisition/rx0")
        truth_pub = TypedPublisher(acq, keys.truth("rx0"), pb.GroundTruth, "acquisition/rx0")
        assert pose_status.wait_for_subscribers(5.0)
        for _ in range(10):
            fix_pub.put(pb.Fix(method="ml-level", status=pb.FIX_OK))
            raw_pub.put(pb.RawFrame(n_channels=3, n_samples=0))
            truth_pub.put(pb.GroundTruth())
            pose_status.put(pb.ServiceStatus(service="pose", instance="rx0"))
            time.sleep(0.01)
        assert _wait(lambda: at_site.count(keys.status("pose", "rx0")) >= 20)
        assert _wait(lambda: keys.cell_config("cell0") in at_pose)
        time.sleep(0.5)
        crossed = sorted(set(at_site))
        print(f"privacy={privacy}: routers linked, cell query answered across in {t_link:.2f} s; "
              f"the site received {len(at_site)} messages on {crossed}")
        private = [k for k in at_site if "/rx/" in k]
        if privacy:
            assert private == []
            # from the receiver host only its status crossed (the cell configuration is the site's own)
            assert [k for k in crossed if k != keys.cell_config("cell0")] == [keys.status("pose", "rx0")]
        else:
            assert {keys.fix("rx0", "ml-level"), keys.raw("rx0"), keys.truth("rx0")} <= set(at_site)
    finally:
        for s in clients:
            s.close()
        r_site.close()
        r_rx.close()


def test_two_hosts_files_are_valid():
    from lps.config_schema import validate_deployment

    for name in ("rx-host.toml", "site-host.toml"):
        assert validate_deployment(load_deployment(TWO / name)) == []
