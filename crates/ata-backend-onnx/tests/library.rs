//! Finding and loading the ONNX Runtime library. Its own test binary (own process): the
//! library is loaded once per process, so the order of these steps matters and is fixed.
#![allow(clippy::unwrap_used)]

mod common;

use ata_backend_onnx::{LibrarySearch, LoadError, OnnxBackend, OnnxOptions, find_library};
use common::testdata;

#[test]
fn library_errors_are_actionable_and_a_found_library_loads() {
    let model = testdata("tiny_vla.onnx");

    // 1. A configured path that does not exist.
    let missing = OnnxOptions {
        library_path: Some("/nonexistent/libonnxruntime.so.1.23.2".into()),
        ..Default::default()
    };
    let e = OnnxBackend::load(&model, &missing).unwrap_err();
    assert!(matches!(e, LoadError::Library(_)), "{e:?}");
    let msg = e.to_string();
    assert!(
        msg.contains("/nonexistent/libonnxruntime.so.1.23.2") && msg.contains("does not exist"),
        "{msg}"
    );
    assert!(msg.contains("onnxruntime==1.23.2"), "{msg}");

    // 2. A file that is not a shared library: dlopen fails, reported (no panic), and the
    //    process can still load the real library afterwards.
    let not_a_library = OnnxOptions { library_path: Some(model.clone()), ..Default::default() };
    let e = OnnxBackend::load(&model, &not_a_library).unwrap_err();
    assert!(matches!(e, LoadError::Library(_)), "{e:?}");
    assert!(e.to_string().contains("could not be loaded"), "{e}");

    // 3. Nothing to find: no env var, no venv.
    let dir = tempfile::tempdir().unwrap();
    let nothing = LibrarySearch { roots: vec![dir.path().into()], ..Default::default() };
    let e = find_library(&nothing).unwrap_err().to_string();
    assert!(e.contains("pip install onnxruntime==1.23.2") && e.contains("ORT_DYLIB_PATH"), "{e}");

    // 4. The search of this process (the repository's .venv wheel) finds and loads it.
    let (found, source) = find_library(&LibrarySearch::from_process(None)).unwrap();
    println!("found {} ({source:?})", found.display());
    let ok = OnnxOptions { library_path: Some(found.clone()), ..Default::default() };
    let b = OnnxBackend::load(&model, &ok).unwrap();
    assert_eq!(b.backend_info().name, "ata-tiny-vla");

    // 5. A second, different library in the same process is refused.
    let copy = dir.path().join("libonnxruntime.so.1.23.2");
    std::fs::copy(&found, &copy).unwrap();
    let other = OnnxOptions { library_path: Some(copy), ..Default::default() };
    let e = OnnxBackend::load(&model, &other).unwrap_err().to_string();
    assert!(e.contains("already loaded from"), "{e}");
}
