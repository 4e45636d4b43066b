//! Start-up failures: each is a clear `LoadError` from `OnnxBackend::load`, never a panic.
#![allow(clippy::unwrap_used)]

mod common;

use ata_backend_onnx::{LoadError, OnnxBackend, OnnxOptions};
use common::testdata;

fn load_err(path: std::path::PathBuf, options: &OnnxOptions) -> LoadError {
    OnnxBackend::load(path, options).unwrap_err()
}

#[test]
fn a_missing_model_file_is_named() {
    let e = load_err(testdata("no_such_model.onnx"), &OnnxOptions::default());
    assert!(matches!(e, LoadError::ModelFile { .. }), "{e:?}");
    let msg = e.to_string();
    assert!(msg.contains("no_such_model.onnx") && msg.contains("does not exist"), "{msg}");
}

#[test]
fn a_file_that_is_not_onnx_is_rejected_by_the_runtime() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("garbage.onnx");
    std::fs::write(&p, b"this is not a protobuf").unwrap();
    let e = load_err(p, &OnnxOptions::default());
    assert!(matches!(e, LoadError::Runtime { .. }), "{e:?}");
    assert!(e.to_string().contains("garbage.onnx: ONNX Runtime: loading the model"), "{e}");
}

#[test]
fn a_wrong_input_name_is_named() {
    let e = load_err(testdata("bad_input_name.onnx"), &OnnxOptions::default());
    let LoadError::Contract { field, reason, .. } = &e else { panic!("{e:?}") };
    assert_eq!(field, "input img_front");
    assert!(reason.contains("the inputs may be: image_front, instruction, state"), "{e}");
    println!("{e}");
}

#[test]
fn a_wrong_input_shape_is_named() {
    let e = load_err(testdata("bad_input_shape.onnx"), &OnnxOptions::default());
    let LoadError::Contract { field, reason, .. } = &e else { panic!("{e:?}") };
    assert_eq!(field, "input image_front");
    assert!(
        reason.contains("float32 [1, 3, 16, 16]") && reason.contains("got float32 [1, 3, 16, 24]"),
        "{e}"
    );
    println!("{e}");
}

#[test]
fn missing_metadata_is_named() {
    let e = load_err(testdata("bad_metadata.onnx"), &OnnxOptions::default());
    let LoadError::Contract { field, reason, .. } = &e else { panic!("{e:?}") };
    assert_eq!(field, "metadata ata.action_dim");
    assert!(reason.contains("missing"), "{e}");
    println!("{e}");
}

#[test]
fn options_are_checked() {
    let e = load_err(testdata("tiny_vla.onnx"), &OnnxOptions { workers: 0, ..Default::default() });
    assert_eq!(e.to_string(), "onnx backend option workers: must be in 1..=64, got 0");
    let e =
        load_err(testdata("tiny_vla.onnx"), &OnnxOptions { queue_depth: 0, ..Default::default() });
    assert!(matches!(e, LoadError::Option { option: "queue_depth", .. }), "{e:?}");
    let zero = OnnxOptions { timeout: std::time::Duration::ZERO, ..Default::default() };
    let e = load_err(testdata("tiny_vla.onnx"), &zero);
    assert!(matches!(e, LoadError::Option { option: "timeout", .. }), "{e:?}");
}
