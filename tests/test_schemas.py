"""The committed generated module matches schemas/lps_v1.proto (fails when it is stale)."""

import subprocess
import sys
from pathlib import Path

import pytest

from lps.msg import encoding_of, file_descriptor_set, message_class, pb, type_from_encoding

ROOT = Path(__file__).resolve().parents[1]


def test_generated_module_is_current(tmp_path):
    pytest.importorskip("grpc_tools")
    subprocess.run([sys.executable, "-m", "grpc_tools.protoc", "-I", str(ROOT / "schemas"),
                    f"--python_out={tmp_path}", str(ROOT / "schemas" / "lps_v1.proto")], check=True)
    fresh = (tmp_path / "lps_v1_pb2.py").read_text()
    committed = (ROOT / "lps" / "msg" / "lps_v1_pb2.py").read_text()
    # The serialized descriptor is what matters; protoc version comments may differ.
    strip = lambda s: [ln for ln in s.splitlines() if not ln.startswith("#")]
    assert strip(fresh) == strip(committed), ("lps/msg/lps_v1_pb2.py is stale: regenerate with "
                                              "python -m grpc_tools.protoc -I schemas --python_out=lps/msg "
                                              "schemas/lps_v1.proto")


def test_every_derived_message_joins_on_frame_ref():
    for name in ("CorrelationPeaks", "ImagePoints", "Fix", "GroundTruth", "RawFrame", "CorrelationTraces"):
        fields = getattr(pb, name).DESCRIPTOR.fields_by_name
        assert fields["frame"].message_type.full_name == "lps.v1.FrameRef", name
        assert fields["header"].message_type.full_name == "lps.v1.Header", name


def test_encoding_names_the_type_and_round_trips():
    enc = encoding_of(pb.RawFrame)
    assert enc == "application/protobuf;lps.v1.RawFrame"
    assert type_from_encoding(enc) == "lps.v1.RawFrame"
    assert type_from_encoding("application/json") is None
    assert message_class("lps.v1.Fix") is pb.Fix
    assert message_class("foxglove.PoseInFrame") is not None


def test_descriptor_set_holds_dependencies():
    from google.protobuf import descriptor_pb2

    fds = descriptor_pb2.FileDescriptorSet.FromString(file_descriptor_set("foxglove.PoseInFrame"))
    names = [f.name for f in fds.file]
    assert names[-1].endswith("PoseInFrame.proto")
    assert any("Timestamp" in n or "timestamp" in n for n in names)
