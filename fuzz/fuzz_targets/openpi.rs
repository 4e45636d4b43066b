//! Arbitrary bytes as one openpi websocket message through the middleware's openpi path: the
//! msgpack size scan and decode (`decode_observation`), then the LIBERO mapping to an
//! `ata.v1.Observation` and the middleware's observation decode. Anything may be rejected;
//! nothing may panic, hang or allocate past the value cap.
#![no_main]

use ata_backend_grpc::DecodeLimits;
use ata_proto::convert::observation_from_proto;
use ata_openpi::codec::decode_observation;
use ata_openpi::{Mapper, OpenpiConfig};
use libfuzzer_sys::fuzz_target;

static QUIET_CAUGHT_PANICS: std::sync::Once = std::sync::Once::new();

fuzz_target!(|data: &[u8]| {
    QUIET_CAUGHT_PANICS.call_once(|| std::panic::set_hook(Box::new(|info| eprintln!("{info}"))));
    let Ok(value) = decode_observation(data) else { return };
    let mapper = Mapper::new(&OpenpiConfig::default()).expect("the default mapping is valid");
    let cameras = mapper.cameras().iter().map(|c| c.camera.clone()).collect::<Vec<_>>();
    let Ok(obs) = mapper.map(&value, &cameras) else { return };
    let limits = DecodeLimits { max_pixels: 64 * 64, max_cameras: 8 };
    let _ = observation_from_proto(obs, &limits);
});
