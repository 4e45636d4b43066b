//! Criterion benchmarks of the guidance hot paths next to a plain frame copy.
//!
//! `cargo bench -p ata-guidance --bench guidance`; `scripts/bench-guidance.sh` adds the numpy/PIL
//! comparison and prints the ratios.

use std::hint::black_box;

use ata_guidance::{
    ActionCone, AttentionGrid, AttentionMasker, CameraPose, DEFAULT_BACKGROUND, EefPose,
    ImageTransform, Intrinsics, MaskOutcome, Orientation, PinholeCamera, RgbFrame, action_guide,
    action_guide_into, action_mask, blend,
};
use criterion::{Criterion, criterion_group, criterion_main};

// The `ata` binary's allocator: large per-frame buffers are recycled instead of page-faulted.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn frame(width: u32, height: u32) -> RgbFrame {
    let data = (0..width * height * 3).map(|i| (i.wrapping_mul(2654435761) >> 24) as u8).collect();
    RgbFrame::new(width, height, data).expect("valid frame")
}

fn grid() -> AttentionGrid {
    let values = (0..256)
        .map(|i| f64::from((i * 37 % 101) as u32) / 101.0 + f64::from(i / 16) * 0.01)
        .collect();
    AttentionGrid::new(16, 16, values).expect("valid grid")
}

fn libero_camera(width: u32, height: u32) -> PinholeCamera {
    PinholeCamera {
        intrinsics: Intrinsics::from_fovy(45.0, width, height).expect("valid fovy"),
        pose: CameraPose::look_at([1.0, 0.0, 1.45], [0.0, 0.0, 0.8], [0.0, 0.0, 1.0])
            .expect("valid view"),
        transform: ImageTransform::Rot180,
    }
}

fn eef() -> EefPose {
    EefPose {
        position: [0.1, 0.05, 0.95],
        orientation: Orientation::QuaternionXyzw([1.0, 0.0, 0.0, 0.0]),
    }
}

fn bench(c: &mut Criterion) {
    let mut group = c.benchmark_group("guidance");
    for (w, h) in [(224u32, 224u32), (640, 480)] {
        let src = frame(w, h);
        group.bench_function(format!("copy_{w}x{h}"), |b| b.iter(|| black_box(src.clone())));
        // The floor of the `_into` variants: copying the frame into a reused buffer.
        let mut out = src.as_bytes().to_vec();
        group.bench_function(format!("copy_into_{w}x{h}"), |b| {
            b.iter(|| {
                out.copy_from_slice(black_box(src.as_bytes()));
                black_box(&out);
            })
        });

        let g = grid();
        let mut masker = AttentionMasker::new();
        group.bench_function(format!("attention_{w}x{h}"), |b| {
            b.iter(|| {
                let mut out = src.clone();
                let mask = masker.guide(black_box(&g), &mut out, DEFAULT_BACKGROUND);
                black_box((out, mask))
            })
        });
        group.bench_function(format!("attention_into_{w}x{h}"), |b| {
            b.iter(|| {
                let outcome = masker.guide_into(black_box(&g), &src, DEFAULT_BACKGROUND, &mut out);
                let _ = black_box((&out, outcome));
            })
        });

        let camera = libero_camera(w, h);
        let pose = eef();
        let cone = ActionCone::along_z(0.15).expect("valid cone");
        assert!(matches!(action_mask(&pose, &cone, &camera, w, h), Ok(MaskOutcome::Applied(_))));
        group.bench_function(format!("action_{w}x{h}"), |b| {
            b.iter(|| {
                let mut out = src.clone();
                let outcome =
                    action_guide(black_box(&pose), &cone, &camera, &mut out, DEFAULT_BACKGROUND);
                black_box((out, outcome))
            })
        });
        group.bench_function(format!("action_into_{w}x{h}"), |b| {
            b.iter(|| {
                let outcome = action_guide_into(
                    black_box(&pose),
                    &cone,
                    &camera,
                    &src,
                    DEFAULT_BACKGROUND,
                    &mut out,
                );
                let _ = black_box((&out, outcome));
            })
        });
    }
    group.finish();
}

/// The attention path's two halves on their own, for profiling.
fn parts(c: &mut Criterion) {
    let (w, h) = (224, 224);
    let src = frame(w, h);
    let g = grid();
    let mut masker = AttentionMasker::new();
    c.bench_function("parts/attention_mask_only_224x224", |b| {
        b.iter(|| black_box(masker.mask(black_box(&g), w, h)))
    });
    let Ok(MaskOutcome::Applied(m)) = masker.mask(&g, w, h) else { return };
    let mut out = src.clone();
    c.bench_function("parts/blend_only_224x224", |b| {
        b.iter(|| blend(black_box(&mut out), &m, DEFAULT_BACKGROUND))
    });
}

criterion_group!(benches, bench, parts);
criterion_main!(benches);
