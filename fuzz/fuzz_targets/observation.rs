//! Arbitrary bytes as an `ata.v1.Observation` through the middleware's decode and validation
//! path: protobuf decode, `observation_from_proto` (limits, images, camera params, state) and
//! `check_observation` against a backend description (what `Pipeline::decode` runs).
//! Anything may be rejected; nothing may panic, hang or allocate past the limits.
#![no_main]

use ata_backend_core::{BackendInfo, CameraSpec, TokenLayout};
use ata_backend_grpc::DecodeLimits;
use ata_proto::convert::{check_observation, observation_from_proto};
use ata_proto::v1 as pb;
use libfuzzer_sys::fuzz_target;
use prost::Message;

fn info() -> BackendInfo {
    let cam = |name: &str, w: u32, h: u32, offset: u32, required: bool| CameraSpec {
        name: name.into(),
        width: w,
        height: h,
        tokens: TokenLayout { grid_rows: 4, grid_cols: 4, token_offset: offset },
        required,
    };
    BackendInfo {
        name: "fuzz".into(),
        version: "0".into(),
        num_layers: 4,
        cameras: vec![cam("agentview", 0, 0, 1, false), cam("wrist", 8, 8, 17, false)],
        action_dim: 7,
        action_horizon: 1,
        supports_attention: true,
        supports_per_head: true,
    }
}

static QUIET_CAUGHT_PANICS: std::sync::Once = std::sync::Once::new();

fuzz_target!(|data: &[u8]| {
    // A panic inside a codec crate is caught by `image_from_proto` (and answered as an error):
    // print it, but do not abort as libfuzzer-sys's hook would. A panic that escapes the
    // target still aborts (libfuzzer-sys catches it and aborts), so it is still a crash.
    QUIET_CAUGHT_PANICS.call_once(|| std::panic::set_hook(Box::new(|info| eprintln!("{info}"))));
    let Ok(obs) = pb::Observation::decode(data) else { return };
    // A small pixel limit keeps every accepted frame cheap; the checks are the same code.
    let limits = DecodeLimits { max_pixels: 64 * 64, max_cameras: 8 };
    let Ok(decoded) = observation_from_proto(obs, &limits) else { return };
    if check_observation(&decoded, &info()).is_ok() {
        for cam in &decoded.cameras {
            let frame = cam.image.to_frame().expect("a validated image converts to a frame");
            assert_eq!(frame.width(), cam.image.width());
        }
    }
});
