"""The live view's JSON and PNG endpoints while an episode runs through `ata serve`.

    ATA_BIN=target/debug/ata .venv/bin/python -m pytest -q tests/live_view/test_live_view.py
"""

from __future__ import annotations

import io
import json
import time
import urllib.error
import urllib.request
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
from ata_client import AtaClient
from ata_serve import Server
from live_view_controller import inputs
from PIL import Image

CAPTURE_INTERVAL_S = 0.11  # live_view::CAPTURE_INTERVAL + margin
GUIDANCE = ("--attention-freq", "2", "--action-step", "3", "--layer", "4")


def get(s: Server, path: str) -> bytes:
    with urllib.request.urlopen(f"http://{s.view}{path}", timeout=5) as r:
        return r.read()


def episodes(s: Server) -> list[dict[str, Any]]:
    body = json.loads(get(s, "/api/episodes"))
    assert body["backend"] == "ata-mock"
    assert body["guided_cameras"] == ["agentview"]
    return body["episodes"]


def png(s: Server, episode: str, camera: str, kind: str) -> Image.Image:
    img = Image.open(io.BytesIO(get(s, f"/api/episodes/{episode}/{camera}/{kind}.png")))
    img.load()
    return img


def test_json_and_png_follow_the_episode(serve: Callable[..., Server]) -> None:
    s = serve(*GUIDANCE)
    page = get(s, "/").decode()
    assert "<title>ata live view</title>" in page and "http" not in page.split("<script>")[1], \
        "the page loads nothing from outside"
    assert episodes(s) == []
    with AtaClient(s.grpc, timeout=10.0) as client:
        obs = inputs(client)
        with client.episode() as ep:
            ep.act(**obs.kwargs())
            first = episodes(s)
            # The page shows a keyed hash of the episode id (a view id), never the id itself:
            # an episode id lets its holder act on the episode.
            assert len(first) == 1 and first[0]["id"] != ep.id and ep.id not in json.dumps(first)
            view = first[0]["id"]
            assert first[0]["step"] == 0 and first[0]["counters"]["attention_steps"] == 1
            for _ in range(4):
                time.sleep(CAPTURE_INTERVAL_S)  # pixels are copied at most every 100 ms
                ep.act(**obs.kwargs())
            (snap,) = episodes(s)
            assert snap["step"] == 4 and snap["seq"] == 5
            counters = dict(snap["counters"])
            # The episode's own guidance, in words (not a Rust Debug string), and its task.
            guidance = counters.pop("guidance")
            assert guidance.startswith("preset ") and "attention every" in guidance, guidance
            assert "Schedule {" not in guidance and snap["instruction"] == "pick up the red cube"
            assert counters.pop("applied_steps") == {"attention": 3, "action": 1}
            assert counters == {"steps": 5, "guided_steps": 4, "attention_steps": 3,
                                "action_steps": 1, "fail_open": 0, "errors": 0}
            assert snap["last"]["attention_scheduled"] and not snap["last"]["action_scheduled"]
            assert snap["last"]["scheduled"] == ["attention"]
            (cam,) = snap["cameras"]
            assert (cam["name"], cam["width"], cam["height"]) == ("agentview", 224, 224)
            assert (cam["frame_step"], cam["attention_step"], cam["action_step"],
                    cam["guided_step"]) == (4, 4, 3, 4)

            frame = png(s, view, "agentview", "frame")
            assert np.array_equal(np.asarray(png(s, ep.id, "agentview", "frame")), np.asarray(frame))
            assert frame.mode == "RGB" and frame.size == (224, 224)
            sent = obs.images["agentview"]
            assert np.array_equal(np.asarray(frame), sent), "the frame is the one sent, lossless"
            for kind in ("attention", "action"):
                mask = np.asarray(png(s, view, "agentview", kind))
                assert mask.shape == (224, 224) and mask.dtype == np.uint8
                assert mask.std() > 10, f"{kind} mask is not flat"
                assert int(mask.max()) - int(mask.min()) > 64, (kind, mask.min(), mask.max())
            guided = np.asarray(png(s, view, "agentview", "guided")).astype(int)
            assert guided.shape == (224, 224, 3)
            assert np.abs(guided - sent).mean() > 5, "guidance changed the frame"
            with pytest.raises(urllib.error.HTTPError) as e:
                get(s, f"/api/episodes/{ep.id}/wrist/frame.png")  # not a guided camera
            assert e.value.code == 404
            with pytest.raises(urllib.error.HTTPError) as e:
                get(s, f"/api/episodes/{ep.id}/agentview/other.png")
            assert e.value.code == 404
        # Ended: the snapshot is gone.
        assert episodes(s) == []
