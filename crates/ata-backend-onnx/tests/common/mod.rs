//! Shared helpers: the shipped test models and their reference data (testdata/, written by
//! scripts/make_test_model.py).
#![allow(dead_code, clippy::unwrap_used)]

use std::path::PathBuf;

use ata_backend_core::{CameraInput, EefPose, Observation, Orientation, RgbImage, RobotState};
use ndarray::{ArrayD, IxDyn};
use ndarray_npy::ReadNpyExt;
use serde_json::Value;

pub fn testdata(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("testdata").join(name)
}

pub fn reference(name: &str) -> PathBuf {
    testdata("reference").join(name)
}

pub fn cases() -> Value {
    let text = std::fs::read_to_string(reference("cases.json")).unwrap();
    serde_json::from_str(&text).unwrap()
}

pub fn npy_f32(name: &str) -> ArrayD<f32> {
    ArrayD::<f32>::read_npy(std::fs::File::open(reference(name)).unwrap()).unwrap()
}

pub fn npy_i64(name: &str) -> ArrayD<i64> {
    ArrayD::<i64>::read_npy(std::fs::File::open(reference(name)).unwrap()).unwrap()
}

pub fn npy_u8(name: &str) -> ArrayD<u8> {
    ArrayD::<u8>::read_npy(std::fs::File::open(reference(name)).unwrap()).unwrap()
}

fn floats(v: &Value) -> Vec<f64> {
    v.as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect()
}

/// The observation of one reference case (images in model order).
pub fn observation(case: &Value) -> Observation {
    let images = case["images"].as_object().unwrap();
    let cameras = images
        .iter()
        .map(|(name, file)| {
            let a = npy_u8(file.as_str().unwrap());
            let (h, w) = (a.shape()[0] as u32, a.shape()[1] as u32);
            let data: Vec<u8> = a.iter().copied().collect();
            CameraInput {
                name: name.clone(),
                image: RgbImage::new(w, h, data).unwrap(),
                camera: None,
            }
        })
        .collect();
    let p = floats(&case["eef_position"]);
    let q = floats(&case["eef_quaternion_xyzw"]);
    Observation {
        cameras,
        instruction: case["instruction"].as_str().unwrap().to_string(),
        state: RobotState {
            eef: Some(EefPose {
                position: [p[0], p[1], p[2]],
                orientation: Orientation::QuaternionXyzw([q[0], q[1], q[2], q[3]]),
            }),
            gripper: floats(&case["gripper"]).iter().map(|v| *v as f32).collect(),
            ..Default::default()
        },
    }
}

pub fn max_abs_diff(a: &[f32], b: &[f32]) -> f64 {
    assert_eq!(a.len(), b.len(), "length mismatch");
    a.iter().zip(b).map(|(x, y)| (f64::from(*x) - f64::from(*y)).abs()).fold(0.0, f64::max)
}

/// `attention[0, layer, head, start..start + n]` of a reference attention array.
pub fn attention_row(
    a: &ArrayD<f32>,
    layer: usize,
    head: usize,
    start: usize,
    n: usize,
) -> Vec<f32> {
    (start..start + n).map(|k| a[IxDyn(&[0, layer, head, k])]).collect()
}
