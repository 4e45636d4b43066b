"""A short LIBERO episode through a real `ata serve` (the built-in mock policy): guidance fires on
the preset's scheduled calls, pictures come from the server's live view, the tables are written."""

from __future__ import annotations

import json
from pathlib import Path

from ata_libero.evaluate import main


def test_short_episode_through_ata_serve(ata_bin: Path, tmp_path: Path) -> None:
    rc = main(["--ata-bin", str(ata_bin), "--suites", "libero_spatial", "--tasks", "1", "--inits", "3",
               "--arms", "baseline,ata", "--max-steps", "52", "--resolution", "128", "--fast-render",
               "--pictures", "2", "--out", str(tmp_path)])
    assert rc == 0
    eps = [json.loads(line) for line in (tmp_path / "episodes.jsonl").read_text().splitlines()]
    by = {e["arm"]: e for e in eps}
    assert {e["task_id"] for e in eps} == {1} and {e["init"] for e in eps} == {3}
    assert by["baseline"]["calls"] == 52 and by["baseline"]["attention_applied"] == 0
    # openvla-libero-spatial: attention every 100 calls (call 0), action cone at call 50
    steps = {s: ap for s, ap in by["ata"]["log"]}
    assert "attention" in steps[0] and "action" in steps[50] and not steps[1]
    assert by["ata"]["errors"] == 0
    md = (tmp_path / "results.md").read_text()
    assert "| baseline |" in md and "| ata |" in md and "Avg S.I.C." in md
    assert (tmp_path / "pictures" / "libero_spatial_ata.png").is_file()


def test_openpi_port_driven_as_openpis_libero_client(ata_bin: Path, tmp_path: Path) -> None:
    """openpi's own WebsocketClientPolicy against ata's openpi port: the arm is the server's guidance,
    the agentview calibration comes from its [openpi.camera_params] (written by the harness)."""
    rc = main(["--ata-bin", str(ata_bin), "--via", "openpi", "--family", "pi0fast", "--suites", "libero_spatial",
               "--tasks", "1", "--inits", "3", "--arms", "ata", "--max-steps", "55", "--resolution", "128",
               "--fast-render", "--pictures", "1", "--out", str(tmp_path)])
    assert rc == 0
    (ep,) = [json.loads(line) for line in (tmp_path / "episodes.jsonl").read_text().splitlines()]
    steps = {s: ap for s, ap in ep["log"]}
    # pi0fast-libero-spatial: attention once (call 0), action cone at call 10; 5 actions per call
    assert ep["calls"] == 11 and "attention" in steps[0] and "action" in steps[10], ep["log"]
    assert (tmp_path / "pictures" / "libero_spatial_ata.png").is_file()
