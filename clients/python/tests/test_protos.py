"""The committed gRPC stubs match the repository's proto/ files (regenerated here, compared byte for byte)."""

from __future__ import annotations

import importlib.util
import sys
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from types import ModuleType

import pytest
import support


def _gen_protos() -> ModuleType:
    path = support.PACKAGE_ROOT / "scripts" / "gen_protos.py"
    spec = importlib.util.spec_from_file_location("ata_gen_protos", path)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules["ata_gen_protos"] = mod
    spec.loader.exec_module(mod)
    return mod


def test_stubs_do_not_drift_from_proto_files(tmp_path: Path) -> None:
    gen = _gen_protos()
    if not (gen.PROTO_ROOT / "ata" / "v1").is_dir():
        pytest.skip(f"no proto/ folder at {gen.PROTO_ROOT} (package used outside the repository)")
    try:
        have = version("grpcio-tools")
    except PackageNotFoundError:
        pytest.skip("grpcio-tools is not installed (pip install 'clients/python[test]')")
    if have != gen.GRPCIO_TOOLS_VERSION:
        pytest.skip(
            f"grpcio-tools {have} installed; the committed stubs come from {gen.GRPCIO_TOOLS_VERSION} "
            "(the test extra pins it), so a byte comparison would not be meaningful"
        )
    fresh = tmp_path / "_proto"
    gen.generate(fresh)
    problems = gen.diff_trees(fresh, gen.OUT_DIR)
    assert not problems, (
        "src/ata_client/_proto drifted from proto/ata/v1; run `python clients/python/scripts/gen_protos.py`:\n"
        + "\n".join(problems)
    )


def test_every_proto_file_has_stubs() -> None:
    gen = _gen_protos()
    if not (gen.PROTO_ROOT / "ata" / "v1").is_dir():
        pytest.skip("no proto/ folder")
    for proto in gen.proto_files():
        stem = proto.stem
        assert (gen.OUT_DIR / "ata" / "v1" / f"{stem}_pb2.py").is_file(), stem


def test_stubs_import_and_describe_the_services() -> None:
    from ata_client.proto import ATA_SERVICE, POLICY_BACKEND_SERVICE, ata_pb2, backend_pb2, types_pb2

    ata = ata_pb2.DESCRIPTOR.services_by_name["AtaService"]
    assert ata.full_name == ATA_SERVICE
    assert {m.name for m in ata.methods} == {"Describe", "StartEpisode", "Act", "Episode", "EndEpisode"}
    episode = ata.methods_by_name["Episode"]
    assert episode.client_streaming and episode.server_streaming  # type: ignore[attr-defined]
    backend = backend_pb2.DESCRIPTOR.services_by_name["PolicyBackend"]
    assert backend.full_name == POLICY_BACKEND_SERVICE
    assert {m.name for m in backend.methods} == {"Info", "Predict", "Attention"}
    # the descriptor pool registers the files under the repository's own paths
    assert types_pb2.DESCRIPTOR.name == "ata/v1/types.proto"
    assert types_pb2.DESCRIPTOR.package == "ata.v1"


def test_wire_roundtrip() -> None:
    from ata_client.proto import ata_pb2, types_pb2

    req = ata_pb2.ActRequest(
        episode_id="e",
        step=3,
        observation=types_pb2.Observation(
            cameras=[
                types_pb2.CameraFrame(
                    name="agentview",
                    image=types_pb2.Image(encoding=types_pb2.IMAGE_ENCODING_RAW_RGB8, width=1, height=1, data=b"abc"),
                )
            ],
            instruction="pick",
        ),
    )
    back = ata_pb2.ActRequest.FromString(req.SerializeToString())
    assert back == req
    assert back.HasField("step") and back.step == 3
    assert not ata_pb2.ActRequest().HasField("step")  # `optional` presence survives generation
