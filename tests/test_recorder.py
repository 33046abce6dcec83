"""The recorder service writes MCAP that decodes with only mcap + mcap-protobuf-support."""

import signal
import subprocess
import sys
import time

from conftest import start_service, stop, wait_alive

from lps.bus.session import open_peer
from lps.bus.typed import TypedPublisher
from lps.msg import pb

DECODE_WITHOUT_PROJECT = r"""
import sys, json
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
out = {"channels": {}, "messages": 0, "seqs": {}}
with open(sys.argv[1], "rb") as f:
    reader = make_reader(f, decoder_factories=[DecoderFactory()])
    for schema, channel, message, decoded in reader.iter_decoded_messages():
        out["channels"][channel.topic] = [schema.name, schema.encoding, channel.message_encoding]
        out["messages"] += 1
        if schema.name.startswith("lps.v1."):      # the derived foxglove/ channels have no lps header
            out["seqs"].setdefault(channel.topic, []).append(decoded.header.topic_seq)
assert not any(m.startswith("lps") for m in sys.modules if m.split(".")[0] in ("lps", "services")), "imported project"
print(json.dumps(out))
"""


def _config(tmp_path, chunk_kb=256):
    cfg = tmp_path / "rec.toml"
    cfg.write_text(f'[deployment]\nname = "rectest"\nservices = ["recorder"]\n'
                   f'[recorder]\ndir = "{tmp_path / "out"}"\nchunk_kb = {chunk_kb}\n')
    return cfg


def _publish(endpoint, n, key="lps/v1/rx/rx0/fix/ml"):
    s = open_peer(connect=[endpoint])
    pub = TypedPublisher(s, key, pb.Fix, "test/pub")
    assert pub.wait_for_subscribers(10)
    for i in range(n):
        pub.put(pb.Fix(method="ml", reason="x" * 200))
    time.sleep(0.5)
    s.close()


def test_recorder_mcap_decodes_without_project(router, tmp_path):
    session, endpoint = router
    proc = start_service("recorder", _config(tmp_path), "main", tmp_path / "rec.log")
    try:
        assert wait_alive(session, "lps/v1/alive/recorder/main", proc=proc), (tmp_path / "rec.log").read_text()
        _publish(endpoint, 40)
    finally:
        assert stop(proc) == 0
    files = list((tmp_path / "out").glob("*.mcap"))
    assert len(files) == 1
    res = subprocess.run([sys.executable, "-I", "-c", DECODE_WITHOUT_PROJECT, str(files[0])],
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    import json

    out = json.loads(res.stdout)
    assert out["channels"]["lps/v1/rx/rx0/fix/ml"] == ["lps.v1.Fix", "protobuf", "protobuf"]
    assert out["seqs"]["lps/v1/rx/rx0/fix/ml"] == list(range(40))
    # the recorder's own status messages are there too, with their schema
    assert any(t.startswith("lps/v1/status/recorder") for t in out["channels"])


def test_sigkill_leaves_a_readable_file(router, tmp_path):
    session, endpoint = router
    proc = start_service("recorder", _config(tmp_path, chunk_kb=4), "main", tmp_path / "rec.log")
    assert wait_alive(session, "lps/v1/alive/recorder/main", proc=proc)
    _publish(endpoint, 300)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    from lps.recording.reader import RecordReader

    f = next((tmp_path / "out").glob("*.mcap"))
    reader = RecordReader(f)
    recs = [r for r in reader.records() if r.topic.endswith("fix/ml")]
    assert reader.truncated  # no footer: cut
    assert len(recs) > 200   # everything up to the last complete chunk
    assert [r.decode().header.topic_seq for r in recs] == list(range(len(recs)))


def test_fast_message_records_are_the_mcap_librarys_bytes():
    """lps.recording.writer._FastWriter packs each Message record at once: the whole file (chunks, indexes,
    statistics, summary) must be byte for byte what mcap's own Writer writes, for every compression."""
    import io

    from mcap.writer import CompressionType, Writer

    from lps.recording.writer import _FastWriter

    def write(cls, compression):
        out = io.BytesIO()
        w = cls(out, chunk_size=4096, compression=compression)
        w.start(profile="", library="t")
        sid = w.register_schema(name="s", encoding="protobuf", data=b"\x00")
        cids = [w.register_channel(topic=f"t{i}", message_encoding="protobuf", schema_id=sid) for i in range(4)]
        for i in range(3000):       # log times out of order, sizes across chunk boundaries
            w.add_message(channel_id=cids[i % 4], log_time=10_000 + 7 * i - 13 * (i % 5), data=bytes([i % 251]) * (i % 700),
                          publish_time=i, sequence=i)
        w.finish()
        return out.getvalue()

    for comp in (CompressionType.NONE, CompressionType.LZ4, CompressionType.ZSTD):
        assert write(_FastWriter, comp) == write(Writer, comp)
