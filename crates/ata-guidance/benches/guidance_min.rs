//! Noise-robust companion of the criterion bench for a shared machine: per case, the minimum
//! and the median over many batches of the time per call (the minimum is what the code costs
//! when nothing else runs on the core). `cargo bench -p ata-guidance --bench guidance_min`;
//! `ATA_KERNEL_PATH=avx512|avx2|baseline` picks the kernels (default: the best this CPU runs).

use std::hint::black_box;
use std::time::Instant;

use ata_guidance::{
    ActionCone, AttentionGrid, AttentionMasker, CameraPose, DEFAULT_BACKGROUND, EefPose,
    ImageTransform, Intrinsics, KernelPath, Orientation, PinholeCamera, RgbFrame, action_guide,
    action_guide_into,
};

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// `(min, median)` microseconds per call of `f` over `batches` batches of `per_batch` calls.
fn time(f: &mut dyn FnMut(), batches: usize, per_batch: usize) -> (f64, f64) {
    for _ in 0..per_batch * 20 {
        f();
    }
    let mut t: Vec<f64> = (0..batches)
        .map(|_| {
            let start = Instant::now();
            for _ in 0..per_batch {
                f();
            }
            start.elapsed().as_secs_f64() * 1e6 / per_batch as f64
        })
        .collect();
    t.sort_by(f64::total_cmp);
    (t[0], t[t.len() / 2])
}

fn main() {
    if let Ok(name) = std::env::var("ATA_KERNEL_PATH") {
        let path = KernelPath::from_name(&name).unwrap_or_else(|e| panic!("ATA_KERNEL_PATH: {e}"));
        KernelPath::set_current(path).expect("supported");
    }
    println!("kernel path {}", KernelPath::current());
    let batches: usize =
        std::env::var("ATA_BENCH_BATCHES").ok().and_then(|v| v.parse().ok()).unwrap_or(400);
    let filter = std::env::args().skip(1).find(|a| !a.starts_with('-')).unwrap_or_default();
    for (w, h) in [(224u32, 224u32), (640, 480)] {
        let data = (0..w * h * 3).map(|i| (i.wrapping_mul(2654435761) >> 24) as u8).collect();
        let src = RgbFrame::new(w, h, data).expect("frame");
        let values = (0..256)
            .map(|i| f64::from((i * 37 % 101) as u32) / 101.0 + f64::from(i / 16) * 0.01)
            .collect();
        let grid = AttentionGrid::new(16, 16, values).expect("grid");
        let camera = PinholeCamera {
            intrinsics: Intrinsics::from_fovy(45.0, w, h).expect("fovy"),
            pose: CameraPose::look_at([1.0, 0.0, 1.45], [0.0, 0.0, 0.8], [0.0, 0.0, 1.0])
                .expect("view"),
            transform: ImageTransform::Rot180,
        };
        let pose = EefPose {
            position: [0.1, 0.05, 0.95],
            orientation: Orientation::QuaternionXyzw([1.0, 0.0, 0.0, 0.0]),
        };
        let cone = ActionCone::along_z(0.15).expect("cone");
        let (mut masker, mut out) = (AttentionMasker::new(), src.as_bytes().to_vec());
        let per = if w == 224 { 20 } else { 4 };
        let run = |name: String, f: &mut dyn FnMut()| {
            if name.contains(filter.as_str()) {
                let (min, med) = time(f, batches, per);
                println!("{name:28} min {min:8.2} us   median {med:8.2} us");
            }
        };
        run(format!("copy_{w}x{h}"), &mut || drop(black_box(src.clone())));
        run(format!("copy_into_{w}x{h}"), &mut || {
            out.copy_from_slice(black_box(src.as_bytes()));
            black_box(&out);
        });
        run(format!("attention_{w}x{h}"), &mut || {
            let mut f = src.clone();
            let _ = black_box(masker.guide(&grid, &mut f, DEFAULT_BACKGROUND));
            black_box(f);
        });
        // In place on an owned frame, no copy (the work does not depend on the pixel values).
        let mut owned = src.clone();
        run(format!("attention_in_place_{w}x{h}"), &mut || {
            let _ = black_box(masker.guide(&grid, &mut owned, DEFAULT_BACKGROUND));
            black_box(&owned);
        });
        run(format!("attention_into_{w}x{h}"), &mut || {
            let _ = black_box(masker.guide_into(&grid, &src, DEFAULT_BACKGROUND, &mut out));
            black_box(&out);
        });
        run(format!("action_{w}x{h}"), &mut || {
            let mut f = src.clone();
            let _ = black_box(action_guide(&pose, &cone, &camera, &mut f, DEFAULT_BACKGROUND));
            black_box(f);
        });
        run(format!("action_in_place_{w}x{h}"), &mut || {
            let _ = black_box(action_guide(&pose, &cone, &camera, &mut owned, DEFAULT_BACKGROUND));
            black_box(&owned);
        });
        run(format!("action_into_{w}x{h}"), &mut || {
            let outcome =
                action_guide_into(&pose, &cone, &camera, &src, DEFAULT_BACKGROUND, &mut out);
            let _ = black_box(outcome);
            black_box(&out);
        });
    }
}
