//! The Rust backend against onnxruntime-in-Python and the torch original, on the reference
//! cases written by scripts/make_test_model.py; plus serving behaviour (concurrency,
//! overload, bad observations, a model without attention).
#![allow(clippy::unwrap_used)]

mod common;

use std::sync::Arc;

use ata_backend_core::{
    AttentionRequest, Backend, BackendError, CallContext, PredictRequest, RgbImage,
};
use ata_backend_onnx::{FeedData, OnnxBackend, OnnxOptions};
use common::*;

const TOLERANCE: f64 = 1e-4;

fn load(name: &str, options: &OnnxOptions) -> OnnxBackend {
    OnnxBackend::load(testdata(name), options).unwrap()
}

#[test]
fn encoded_inputs_equal_the_python_feeds() {
    for model in ["tiny_vla", "tiny_vla_noattn"] {
        let b =
            load(&format!("{model}.onnx"), &OnnxOptions { warm_up: false, ..Default::default() });
        for case in cases()[model]["cases"].as_array().unwrap() {
            let feeds = b.contract().encode(&observation(case)).unwrap();
            for (name, file) in case["feeds"].as_object().unwrap() {
                let feed = feeds.iter().find(|f| &f.name == name).unwrap();
                let file = file.as_str().unwrap();
                match &feed.data {
                    FeedData::I64(ids) => {
                        let want: Vec<i64> = npy_i64(file).iter().copied().collect();
                        assert_eq!(ids, &want, "{model} {name}");
                    }
                    FeedData::F32(v) => {
                        let want = npy_f32(file);
                        assert_eq!(
                            feed.shape,
                            want.shape().iter().map(|d| *d as i64).collect::<Vec<_>>()
                        );
                        let want: Vec<f32> = want.iter().copied().collect();
                        let d = max_abs_diff(v, &want);
                        // Images: the same f32 operations as numpy, so exact; state: f64 maths.
                        assert!(d <= 1e-6, "{model} {name}: {d:e}");
                    }
                    FeedData::I32(_) => panic!("{model} {name}: unexpected int32 feed"),
                }
            }
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn actions_and_attention_match_onnxruntime_and_torch() {
    let b = load("tiny_vla.onnx", &OnnxOptions::default());
    let info = b.info().await.unwrap();
    let ctx = CallContext::default();
    let (mut worst_ort, mut worst_torch) = (0f64, 0f64);
    for case in cases()["tiny_vla"]["cases"].as_array().unwrap() {
        let obs = observation(case);
        let chunk = b.predict(PredictRequest { observation: &obs, context: &ctx }).await.unwrap();
        chunk.check(&info).unwrap();
        let out = &case["outputs"]["actions"];
        let ort: Vec<f32> = npy_f32(out["ort"].as_str().unwrap()).iter().copied().collect();
        let torch: Vec<f32> = npy_f32(out["torch"].as_str().unwrap()).iter().copied().collect();
        worst_ort = worst_ort.max(max_abs_diff(&chunk.values, &ort));
        worst_torch = worst_torch.max(max_abs_diff(&chunk.values, &torch));

        let out = &case["outputs"]["attention"];
        let ort = npy_f32(out["ort"].as_str().unwrap());
        let torch = npy_f32(out["torch"].as_str().unwrap());
        let heads = ort.shape()[2];
        let cameras: Vec<String> = info.cameras.iter().map(|c| c.name.clone()).collect();
        for layer in 0..info.num_layers {
            for per_head in [true, false] {
                let req = AttentionRequest {
                    observation: &obs,
                    layer,
                    cameras: &cameras,
                    per_head,
                    context: &ctx,
                };
                let got = b.attention(req).await.unwrap();
                assert_eq!(got.len(), 2);
                for (a, spec) in got.iter().zip(&info.cameras) {
                    let t = spec.tokens;
                    let (start, n) =
                        (t.token_offset as usize, (t.grid_rows * t.grid_cols) as usize);
                    assert_eq!(
                        (a.camera.as_str(), a.grid_rows, a.grid_cols),
                        (spec.name.as_str(), t.grid_rows, t.grid_cols)
                    );
                    let expect = |arr: &ndarray::ArrayD<f32>| -> Vec<f32> {
                        let rows: Vec<Vec<f32>> = (0..heads)
                            .map(|h| attention_row(arr, layer as usize, h, start, n))
                            .collect();
                        if per_head {
                            rows.concat()
                        } else {
                            (0..n)
                                .map(|k| rows.iter().map(|r| r[k]).sum::<f32>() / heads as f32)
                                .collect()
                        }
                    };
                    assert_eq!(a.heads as usize, if per_head { heads } else { 1 });
                    worst_ort = worst_ort.max(max_abs_diff(&a.values, &expect(&ort)));
                    worst_torch = worst_torch.max(max_abs_diff(&a.values, &expect(&torch)));
                    a.grid(&t).unwrap();
                }
            }
        }
    }
    println!(
        "tiny_vla: max |rust - onnxruntime(python)| = {worst_ort:.3e}, max |rust - torch| = {worst_torch:.3e}"
    );
    assert!(worst_ort <= TOLERANCE, "rust vs onnxruntime: {worst_ort:e}");
    assert!(worst_torch <= TOLERANCE, "rust vs torch: {worst_torch:e}");
}

#[tokio::test]
async fn a_model_without_attention_serves_predict_only() {
    let b = load("tiny_vla_noattn.onnx", &OnnxOptions::default());
    let info = b.info().await.unwrap();
    assert!(!info.supports_attention && !info.supports_per_head);
    assert_eq!((info.cameras.len(), info.num_layers), (1, 1));
    let ctx = CallContext::default();
    let mut worst = 0f64;
    for case in cases()["tiny_vla_noattn"]["cases"].as_array().unwrap() {
        let obs = observation(case);
        let chunk = b.predict(PredictRequest { observation: &obs, context: &ctx }).await.unwrap();
        for src in ["ort", "torch"] {
            let want: Vec<f32> = npy_f32(case["outputs"]["actions"][src].as_str().unwrap())
                .iter()
                .copied()
                .collect();
            worst = worst.max(max_abs_diff(&chunk.values, &want));
        }
        let cams = vec!["front".to_string()];
        let req = AttentionRequest {
            observation: &obs,
            layer: 0,
            cameras: &cams,
            per_head: false,
            context: &ctx,
        };
        match b.attention(req).await {
            Err(BackendError::Unsupported(m)) => {
                assert!(
                    m.contains("no \"attention\" output") && m.contains("tiny_vla_noattn.onnx"),
                    "{m}"
                );
            }
            other => panic!("expected Unsupported, got {other:?}"),
        }
    }
    println!("tiny_vla_noattn: max |rust - reference| = {worst:.3e}");
    assert!(worst <= TOLERANCE, "{worst:e}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn concurrent_episodes_get_the_same_answers() {
    let b = Arc::new(load(
        "tiny_vla.onnx",
        &OnnxOptions { workers: 2, queue_depth: 64, ..Default::default() },
    ));
    let case = cases()["tiny_vla"]["cases"][0].clone();
    let obs = Arc::new(observation(&case));
    let ctx = CallContext::default();
    let first = b.predict(PredictRequest { observation: &obs, context: &ctx }).await.unwrap();
    let mut tasks = Vec::new();
    for i in 0..32u64 {
        let (b, obs) = (Arc::clone(&b), Arc::clone(&obs));
        tasks.push(tokio::spawn(async move {
            let ctx = CallContext { episode_id: format!("ep{}", i % 4), step: i };
            b.predict(PredictRequest { observation: &obs, context: &ctx }).await
        }));
    }
    for t in tasks {
        assert_eq!(t.await.unwrap().unwrap(), first);
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_full_queue_answers_overloaded() {
    let b =
        load("tiny_vla.onnx", &OnnxOptions { workers: 1, queue_depth: 1, ..Default::default() });
    let obs = observation(&cases()["tiny_vla"]["cases"][0]);
    let ctx = CallContext::default();
    let calls = (0..64).map(|_| b.predict(PredictRequest { observation: &obs, context: &ctx }));
    let results = futures_join_all(calls).await;
    let overloaded =
        results.iter().filter(|r| matches!(r, Err(BackendError::Overloaded(_)))).count();
    let ok = results.iter().filter(|r| r.is_ok()).count();
    assert!(overloaded > 0 && ok > 0 && ok + overloaded == 64, "ok {ok}, overloaded {overloaded}");
    if let Some(Err(e)) = results.iter().find(|r| r.is_err()) {
        assert!(e.to_string().contains("queue_depth 1"), "{e}");
    }
    // The backend still serves once the burst is over.
    assert!(b.predict(PredictRequest { observation: &obs, context: &ctx }).await.is_ok());
}

/// Polls every future in one task (so all calls are submitted before any completes).
async fn futures_join_all<F: std::future::Future>(
    futures: impl Iterator<Item = F>,
) -> Vec<F::Output> {
    let mut pinned: Vec<_> = futures.map(Box::pin).collect();
    let mut out: Vec<Option<F::Output>> = pinned.iter().map(|_| None).collect();
    std::future::poll_fn(|cx| {
        let mut pending = false;
        for (f, slot) in pinned.iter_mut().zip(out.iter_mut()) {
            if slot.is_none() {
                match f.as_mut().poll(cx) {
                    std::task::Poll::Ready(v) => *slot = Some(v),
                    std::task::Poll::Pending => pending = true,
                }
            }
        }
        if pending { std::task::Poll::Pending } else { std::task::Poll::Ready(()) }
    })
    .await;
    out.into_iter().map(|o| o.unwrap()).collect()
}

fn invalid_field(r: Result<impl std::fmt::Debug, BackendError>) -> (String, String) {
    match r {
        Err(BackendError::InvalidInput { field, reason }) => (field, reason),
        other => panic!("expected InvalidInput, got {other:?}"),
    }
}

#[tokio::test]
async fn bad_observations_are_rejected_with_the_field() {
    let b = load("tiny_vla.onnx", &OnnxOptions::default());
    let ctx = CallContext::default();
    let good = observation(&cases()["tiny_vla"]["cases"][0]);
    let predict = |obs| {
        let b = &b;
        let ctx = &ctx;
        async move { b.predict(PredictRequest { observation: &obs, context: ctx }).await }
    };

    let mut o = good.clone();
    o.cameras[1].image = RgbImage::new(16, 16, vec![0u8; 16 * 16 * 3]).unwrap();
    let (field, reason) = invalid_field(predict(o).await);
    assert_eq!(field, "observation.cameras[1].image");
    assert!(reason.contains("16x16 but the model expects 32x32"), "{reason}");

    let mut o = good.clone();
    o.cameras.remove(0);
    let (field, reason) = invalid_field(predict(o).await);
    assert_eq!(field, "observation.cameras");
    assert!(reason.contains("\"agentview\" is missing"), "{reason}");

    let mut o = good.clone();
    o.cameras[0].name = "top".into();
    assert_eq!(invalid_field(predict(o).await).0, "observation.cameras[0].name");

    let mut o = good.clone();
    o.instruction = "x".repeat(65);
    let (field, reason) = invalid_field(predict(o).await);
    assert_eq!(field, "instruction");
    assert!(reason.contains("65 UTF-8 bytes") && reason.contains("at most 64"), "{reason}");

    let mut o = good.clone();
    o.state.eef = None;
    assert_eq!(invalid_field(predict(o).await).0, "state.eef");

    let mut o = good.clone();
    o.state.gripper.push(0.0);
    assert_eq!(invalid_field(predict(o).await).0, "state.gripper");

    let cams = vec!["agentview".to_string()];
    let req = AttentionRequest {
        observation: &good,
        layer: 3,
        cameras: &cams,
        per_head: false,
        context: &ctx,
    };
    let (field, reason) = invalid_field(b.attention(req).await);
    assert_eq!(field, "layer");
    assert!(reason.contains("has 3 layers"), "{reason}");
    let cams = vec!["side".to_string()];
    let req = AttentionRequest {
        observation: &good,
        layer: 0,
        cameras: &cams,
        per_head: false,
        context: &ctx,
    };
    assert_eq!(invalid_field(b.attention(req).await).0, "cameras");

    // Still healthy after the errors.
    assert!(predict(good).await.is_ok());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn slow_calls_answer_deadline_exceeded() {
    // One inference thread, ~1.6 ms a run: of 8 calls at once, the later ones wait far
    // longer than the 2 ms timeout (timer granularity is 1 ms, so one call alone may pass).
    let options = OnnxOptions {
        workers: 1,
        intra_threads: 1,
        timeout: std::time::Duration::from_millis(2),
        ..Default::default()
    };
    let b = load("tiny_vla.onnx", &options);
    let obs = observation(&cases()["tiny_vla"]["cases"][0]);
    let ctx = CallContext::default();
    let calls = (0..8).map(|_| b.predict(PredictRequest { observation: &obs, context: &ctx }));
    let results = futures_join_all(calls).await;
    let late = results
        .iter()
        .filter(|r| matches!(r, Err(BackendError::DeadlineExceeded(m)) if m.contains("timeout")))
        .count();
    let ok = results.iter().filter(|r| r.is_ok()).count();
    assert!(late > 0 && late + ok == 8, "{results:?}");
}
