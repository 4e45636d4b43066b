//! Arbitrary bytes as `ata mask action`'s SCENE.json: parsing and validation
//! (`crates/ata/src/scene.rs`, compiled in here as it is), then the action mask of an accepted
//! scene on a small frame. Errors must name a field; nothing may panic.
#![no_main]

#[allow(dead_code, missing_docs)]
#[path = "../../crates/ata/src/scene.rs"]
mod scene;

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else { return };
    match scene::Scene::from_json(text) {
        Ok(s) => {
            let _ = ata_guidance::action_mask(&s.eef, &s.cone, &s.camera, 24, 16);
        }
        Err(e) => assert!(!e.field.is_empty(), "an error names its field: {e}"),
    }
});
