"""The real, unmodified `openpi-client` from PyPI drives `ata serve` over openpi's protocol.

Run in .venv-openpi (openpi-client pins numpy<2):

    ATA_BIN=target/debug/ata .venv-openpi/bin/python -m pytest -q tests/openpi
"""

from __future__ import annotations

import json
import urllib.error
import urllib.request
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import websockets.sync.client
from ata_serve import ROOT, Server
from openpi_client import msgpack_numpy
from openpi_client.websocket_client_policy import WebsocketClientPolicy
from PIL import Image

# openpi-client 0.1.2 calls websockets' connect() outside a `with` (deprecated in websockets 14+).
pytestmark = pytest.mark.filterwarnings(
    "ignore:connect\\(\\) must be used as a context manager:DeprecationWarning")

ATTENTION_FREQ = 2  # attention-guided on steps 0, 2, 4, ...
ACTION_STEP = 3  # action-guided on step 3


def scene_config(tmp: Path) -> Path:
    """A config whose `[openpi]` section gives the `agentview` camera the example scene's
    calibration, so the action-guided strategy can fire on openpi observations."""
    cam = json.loads((ROOT / "examples" / "scene.json").read_text())["camera"]
    flat = [v for row in cam["camera_to_world"] for v in row]
    path = tmp / "ata.toml"
    path.write_text(
        "[openpi]\npreset = \"libero\"\n"
        "[openpi.camera_params.agentview]\n"
        f"fx = {cam['fx']}\nfy = {cam['fy']}\ncx = {cam['cx']}\ncy = {cam['cy']}\n"
        f"camera_to_world = {json.dumps(flat)}\nimage_transform = \"{cam['image_transform']}\"\n"
    )
    return path


def libero_obs() -> dict[str, Any]:
    """An observation as openpi's examples/libero/main.py sends it."""
    scene = json.loads((ROOT / "examples" / "scene.json").read_text())
    frame = np.asarray(Image.open(ROOT / "examples" / "frame.png").convert("RGB"))
    state = np.concatenate([scene["eef"]["position"], scene["eef"]["axis_angle"], [0.04, -0.04]])
    return {
        "observation/image": frame,
        "observation/wrist_image": np.ascontiguousarray(frame[::-1]),
        "observation/state": state.astype(np.float32),
        "prompt": "pick up the red cube",
    }


@pytest.fixture()
def server(serve: Callable[..., Server], tmp_path: Path) -> Server:
    return serve("--config", str(scene_config(tmp_path)), "--attention-freq", str(ATTENTION_FREQ),
                 "--action-step", str(ACTION_STEP), "--layer", "4")


def host_port(s: Server) -> tuple[str, int]:
    host, port = s.openpi.rsplit(":", 1)
    return host, int(port)


def test_healthz(server: Server) -> None:
    with urllib.request.urlopen(f"http://{server.openpi}/healthz", timeout=5) as r:
        assert r.status == 200
        assert r.read() == b"OK\n"
    with pytest.raises(urllib.error.HTTPError) as e:
        urllib.request.urlopen(f"http://{server.openpi}/", timeout=5)
    assert e.value.code == 426


def test_episode_with_guidance_on_the_scheduled_steps(server: Server) -> None:
    host, port = host_port(server)
    policy = WebsocketClientPolicy(host=host, port=port)
    meta = policy.get_server_metadata()
    assert meta["server"] == "ata" and meta["backend"] == "ata-mock"
    assert meta["action_horizon"] == 8 and meta["action_dim"] == 7
    assert meta["guided_cameras"] == ["agentview"]
    obs = libero_obs()
    steps = 6
    for i in range(steps):
        result = policy.infer(obs)
        actions = result["actions"]
        assert isinstance(actions, np.ndarray) and actions.dtype == np.float32
        assert actions.shape == (8, 7) and np.isfinite(actions).all()
        ata = result["ata"]
        assert ata["step"] == i, "one connection is one episode counted from 0"
        assert ata["attention_applied"] == (i % ATTENTION_FREQ == 0), (i, ata)
        assert ata["action_applied"] == (i == ACTION_STEP), (i, ata)
        assert result["server_timing"]["infer_ms"] > 0
    policy._ws.close()  # the client has no close(); end the episode as a controller would.
    assert server.metric("ata_requests_total", method="openpi.infer", code="OK") == steps
    applied_attention = len([i for i in range(steps) if i % ATTENTION_FREQ == 0])
    assert server.metric("ata_guidance_outcomes_total", strategy="attention",
                         outcome="applied") == applied_attention
    assert server.metric("ata_guidance_outcomes_total", strategy="action", outcome="applied") == 1

    # A new connection is a new episode: the step count starts again at 0.
    again = WebsocketClientPolicy(host=host, port=port)
    assert again.get_server_metadata()["episode_id"] != meta["episode_id"]
    first = again.infer(obs)["ata"]
    assert first["step"] == 0 and first["attention_applied"]
    again._ws.close()


def bad(obs: dict[str, Any]) -> dict[str, Any]:
    return {**libero_obs(), **obs}


@pytest.mark.parametrize(("obs", "message"), [
    ({"observation/image": None}, "observation/image: expected a numpy array, got None"),
    ({"observation/image": np.zeros((224, 224, 3), np.int16)},
     "observation/image: image dtype int16 is not supported"),
    ({"observation/image": np.zeros((224, 224), np.uint8)},
     "observation/image: image of shape (224, 224) must be (H, W, 3) or (3, H, W)"),
    ({"observation/image": np.zeros((100, 120, 3), np.uint8)},
     "frame is 120x100 but the backend expects 224x224"),
    ({"observation/state": np.zeros(7, np.float32)},
     "observation/state: has 7 values but the layout \"eef_pos,eef_axis_angle,gripper:2\" needs 8"),
    ({"prompt": 3}, "prompt: must be a string, got an integer"),
])
def test_bad_observations_give_a_clear_error(server: Server, obs: dict[str, Any],
                                             message: str) -> None:
    host, port = host_port(server)
    policy = WebsocketClientPolicy(host=host, port=port)
    with pytest.raises(RuntimeError) as e:
        policy.infer(bad(obs))
    assert "Error in inference server" in str(e.value)
    assert message in str(e.value), str(e.value)


def test_missing_key_closes_with_1011(server: Server) -> None:
    """What openpi's server does on an error: the message as text, then close 1011."""
    obs = libero_obs()
    del obs["observation/image"]
    with websockets.sync.client.connect(f"ws://{server.openpi}", compression=None,
                                        max_size=None) as ws:
        msgpack_numpy.unpackb(ws.recv())  # metadata
        ws.send(msgpack_numpy.packb(obs))
        text = ws.recv()
        assert isinstance(text, str)
        assert text.startswith("bad observation: observation/image: missing from the observation")
        assert "the observation has keys:" in text and "observation/state" in text
        with pytest.raises(websockets.exceptions.ConnectionClosedError):
            ws.recv()
        assert ws.close_code == 1011
    errors = server.metric("ata_requests_total", method="openpi.infer", code="OK")
    assert errors == 0


def test_api_key(serve: Callable[..., Server], tmp_path: Path) -> None:
    token = tmp_path / "token"
    token.write_text("s3cret-token\n")
    s = serve("--auth-token-file", str(token))
    host, port = host_port(s)
    with pytest.raises(websockets.exceptions.InvalidStatus) as e:
        WebsocketClientPolicy(host=host, port=port)
    assert e.value.response.status_code == 401
    policy = WebsocketClientPolicy(host=host, port=port, api_key="s3cret-token")
    assert policy.infer(libero_obs())["actions"].shape == (8, 7)
    policy._ws.close()
