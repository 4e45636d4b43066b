//! Arbitrary bytes as a policy backend's reply, through the checks the middleware runs on
//! it: the first byte picks `Info` (the wire scan, `info_from_proto`, `BackendInfo::validate`),
//! `Attention` (the wire scan, decode, each camera's grid checked against a layout that
//! passed `validate`, as the pipeline does) or `Predict` (decode, the chunk checked against
//! the description). A hostile backend may be refused; nothing may panic or allocate past the
//! documented caps (a wrapping `heads x rows x cols` once aborted the middleware).
#![no_main]

use ata_backend_core::{BackendInfo, CameraSpec, TokenLayout};
use ata_proto::convert::{
    attention_from_proto, info_from_proto, predict_response_from_proto,
};
use ata_proto::codec::decode_checked;
use ata_proto::v1 as pb;
use libfuzzer_sys::fuzz_target;

fn fixed_info() -> BackendInfo {
    BackendInfo {
        name: "fuzz".into(),
        version: "0".into(),
        num_layers: 4,
        cameras: vec![CameraSpec {
            name: "agentview".into(),
            width: 0,
            height: 0,
            tokens: TokenLayout { grid_rows: 4, grid_cols: 4, token_offset: 1 },
            required: false,
        }],
        action_dim: 7,
        action_horizon: 2,
        supports_attention: true,
        supports_per_head: true,
    }
}

fuzz_target!(|data: &[u8]| {
    let Some((&kind, bytes)) = data.split_first() else { return };
    match kind % 3 {
        0 => {
            let Ok(info) = decode_checked::<pb::BackendInfo>(bytes) else { return };
            let info = info_from_proto(info);
            if info.validate().is_ok() {
                // What validate admits is small enough to size buffers from.
                for c in &info.cameras {
                    let cells = c.tokens.grid_rows as usize * c.tokens.grid_cols as usize;
                    assert!(cells <= ata_backend_core::limits::MAX_GRID_TOKENS as usize);
                }
                let _ = vec![0f32; info.action_horizon as usize * info.action_dim as usize];
            }
        }
        1 => {
            let Ok(reply) = decode_checked::<pb::AttentionResponse>(bytes) else { return };
            let info = fixed_info();
            for a in reply.cameras.into_iter().map(attention_from_proto) {
                // The fixed layout, and the reply's own dims as a layout when a description
                // with them would pass validation.
                let _ = a.grid(&info.cameras[0].tokens);
                let own = TokenLayout { grid_rows: a.grid_rows, grid_cols: a.grid_cols, token_offset: 0 };
                let mut described = fixed_info();
                described.cameras[0].tokens = own;
                if described.validate().is_ok() {
                    let _ = a.grid(&own);
                }
            }
        }
        _ => {
            let Ok(reply) = decode_checked::<pb::PredictResponse>(bytes) else { return };
            if let Ok(chunk) = predict_response_from_proto(reply) {
                let _ = chunk.check(&fixed_info());
            }
        }
    }
});
