"""McapRecorder: schemas, rotation by size and by age."""

import os
import time

from lps.msg import pb
from lps.recording.reader import RecordReader
from lps.recording.writer import McapRecorder


def _fix(i):
    return pb.Fix(method="ml", reason=os.urandom(300).hex(), residual_rms_mm=float(i)).SerializeToString()


def test_rotation_by_size_keeps_every_message(tmp_path):
    rec = McapRecorder(tmp_path, prefix="t", rotate_bytes=20_000, chunk_size=4096)
    for i in range(300):
        assert rec.write("lps/v1/rx/rx0/fix/ml", "lps.v1.Fix", _fix(i))
    rec.close()
    assert len(rec.files) >= 3
    values = [r.decode().residual_rms_mm for f in rec.files for r in RecordReader(f).records()]
    assert values == [float(i) for i in range(300)]


def test_rotation_by_age(tmp_path):
    rec = McapRecorder(tmp_path, prefix="t", rotate_s=0.2)
    rec.write("k", "lps.v1.Fix", _fix(0))
    time.sleep(0.3)
    rec.write("k", "lps.v1.Fix", _fix(1))
    rec.close()
    assert len(rec.files) == 2


def test_unknown_type_is_refused_and_counted(tmp_path):
    with McapRecorder(path=tmp_path / "a.mcap") as rec:
        assert not rec.write("k", "no.such.Type", b"")
        assert rec.unknown_types == 1
