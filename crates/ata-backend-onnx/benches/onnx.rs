//! Latency of the embedded ONNX backend: predict and the attention probe through the
//! `Backend` trait (async call -> inference thread -> answer), against the bare ONNX Runtime
//! run of the same model on pre-built tensors, so the backend's own share is visible.
//!
//!     cargo bench -p ata-backend-onnx --bench onnx
//!     ATA_ONNX_BENCH_MODEL=path/to/policy.onnx ATA_ONNX_BENCH_ITERS=500 cargo bench -p ata-backend-onnx --bench onnx

use std::borrow::Cow;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use ata_backend_core::{
    AttentionRequest, Backend, CallContext, CameraInput, EefPose, Observation, Orientation,
    PredictRequest, RgbImage, RobotState,
};
use ata_backend_onnx::{
    Contract, FeedData, LibrarySearch, OnnxBackend, OnnxOptions, StateItem, ort_environment,
};
use ort::session::{HasSelectedOutputs, OutputSelector, RunOptions, Session, SessionInputValue};
use ort::value::{DynValue, Tensor};

struct Stats {
    p50: Duration,
    p90: Duration,
    p99: Duration,
    mean: Duration,
}

fn stats(mut v: Vec<Duration>) -> Stats {
    v.sort();
    let at = |q: f64| v[((v.len() - 1) as f64 * q).round() as usize];
    let mean = v.iter().sum::<Duration>() / v.len() as u32;
    Stats { p50: at(0.5), p90: at(0.9), p99: at(0.99), mean }
}

fn us(d: Duration) -> f64 {
    d.as_secs_f64() * 1e6
}

fn line(label: &str, s: &Stats) {
    println!(
        "  {label:<34} p50 {:>8.1} us  p90 {:>8.1} us  p99 {:>8.1} us  mean {:>8.1} us",
        us(s.p50),
        us(s.p90),
        us(s.p99),
        us(s.mean)
    );
}

fn paired(iters: usize, mut a: impl FnMut(), mut b: impl FnMut()) -> (Stats, Stats) {
    for _ in 0..iters / 10 + 5 {
        a();
        b();
    }
    let (mut ta, mut tb) = (Vec::with_capacity(iters), Vec::with_capacity(iters));
    for _ in 0..iters {
        let t = Instant::now();
        a();
        ta.push(t.elapsed());
        let t = Instant::now();
        b();
        tb.push(t.elapsed());
    }
    (stats(ta), stats(tb))
}

fn time<F: FnMut()>(iters: usize, mut f: F) -> Stats {
    for _ in 0..iters / 10 + 5 {
        f();
    }
    stats(
        (0..iters)
            .map(|_| {
                let t = Instant::now();
                f();
                t.elapsed()
            })
            .collect(),
    )
}

/// A plausible observation for any contract-following model (deterministic pixels).
fn observation(c: &Contract) -> Observation {
    let cameras = c
        .cameras
        .iter()
        .map(|cam| {
            let n = (cam.width * cam.height * 3) as usize;
            let data: Vec<u8> = (0..n).map(|i| ((i * 7919) % 251) as u8).collect();
            CameraInput {
                name: cam.name.clone(),
                image: RgbImage::new(cam.width, cam.height, data).expect("image"),
                camera: None,
            }
        })
        .collect();
    let mut state = RobotState {
        eef: Some(EefPose {
            position: [0.1, -0.2, 0.3],
            orientation: Orientation::QuaternionXyzw([0.0, 0.0, 0.38268343, 0.92387953]),
        }),
        gripper: vec![0.02, 0.02],
        joint_positions: vec![0.0; 7],
        ..Default::default()
    };
    if let Some((layout, _)) = &c.state {
        for item in &layout.items {
            match item {
                StateItem::Gripper(Some(n)) => state.gripper = vec![0.02; *n],
                StateItem::Joints(Some(n)) => state.joint_positions = vec![0.0; *n],
                StateItem::Extra(name, n) => {
                    state.extra.insert(name.clone(), vec![0.0; n.unwrap_or(1)]);
                }
                _ => {}
            }
        }
    }
    Observation { cameras, instruction: "pick up the red block".into(), state }
}

fn raw_inputs(c: &Contract, obs: &Observation) -> Vec<(String, DynValue)> {
    c.encode(obs)
        .expect("encode")
        .into_iter()
        .map(|f| {
            let v: DynValue = match f.data {
                FeedData::F32(v) => Tensor::from_array((f.shape, v)).expect("tensor").into_dyn(),
                FeedData::I64(v) => Tensor::from_array((f.shape, v)).expect("tensor").into_dyn(),
                FeedData::I32(v) => Tensor::from_array((f.shape, v)).expect("tensor").into_dyn(),
            };
            (f.name, v)
        })
        .collect()
}

/// One step through `ata serve` (gRPC on loopback, stateless unary Act, no guidance) against
/// the same backend called directly, interleaved: the middleware's share of a step.
fn middleware_share(rt: &tokio::runtime::Runtime, model: &std::path::Path, iters: usize) {
    use ata_proto::v1 as pb;
    let options = OnnxOptions { intra_threads: 1, ..Default::default() };
    let (Ok(served), Ok(direct)) =
        (OnnxBackend::load(model, &options), OnnxBackend::load(model, &options))
    else {
        eprintln!("cannot load the model for the middleware run");
        return;
    };
    let obs = observation(direct.contract());
    let request = pb::ActRequest {
        observation: Some(ata_proto::convert::observation_to_proto(&obs)),
        step: Some(1),
        ..Default::default()
    };
    let mut config = ata_server::Config {
        listen: "127.0.0.1:0".parse().expect("addr"),
        metrics_listen: "off".into(),
        ..Default::default()
    };
    config.guidance.preset = "none".into();
    let (server, mut client) = rt.block_on(async {
        let server = ata_server::start(config, std::sync::Arc::new(served)).await.expect("start");
        let url = format!("http://{}", server.addr);
        let channel = tonic::transport::Endpoint::from_shared(url)
            .expect("url")
            .tcp_nodelay(true)
            .connect()
            .await
            .expect("connect");
        let client = pb::ata_service_client::AtaServiceClient::new(channel)
            .max_decoding_message_size(64 << 20)
            .max_encoding_message_size(64 << 20);
        // The first Act waits until the server has read the backend's Info.
        for _ in 0..200 {
            let mut c: pb::ata_service_client::AtaServiceClient<tonic::transport::Channel> =
                client.clone();
            if c.act(request.clone()).await.is_ok() {
                break;
            }
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
        (server, client)
    });
    let ctx = CallContext::default();
    let (direct_t, through_t) = paired(
        iters,
        || {
            rt.block_on(direct.predict(PredictRequest { observation: &obs, context: &ctx }))
                .expect("predict");
        },
        || {
            rt.block_on(client.act(request.clone())).expect("act");
        },
    );
    println!(
        "
through the middleware (gRPC loopback, unguided stateless Act, intra_threads 1)"
    );
    line("backend predict, called directly", &direct_t);
    line("Act through ata serve", &through_t);
    println!(
        "  -> middleware's share of a step: {:.1}% ({:+.1} us at p50)",
        100.0 * (1.0 - us(direct_t.p50) / us(through_t.p50)),
        us(through_t.p50) - us(direct_t.p50)
    );
    let _ = rt.block_on(server.stop());
}

fn main() {
    let model = std::env::var_os("ATA_ONNX_BENCH_MODEL").map(PathBuf::from).unwrap_or_else(|| {
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("testdata").join("tiny_vla.onnx")
    });
    let iters: usize =
        std::env::var("ATA_ONNX_BENCH_ITERS").ok().and_then(|s| s.parse().ok()).unwrap_or(2000);
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .expect("runtime");
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    println!("ata-backend-onnx bench: {} ({iters} iterations, {cores} cores)", model.display());

    for (intra, spinning) in [(1usize, false), (0, false), (0, true)] {
        let options = OnnxOptions { intra_threads: intra, spinning, ..Default::default() };
        let backend = match OnnxBackend::load(&model, &options) {
            Ok(b) => b,
            Err(e) => {
                eprintln!("cannot load the model: {e}");
                std::process::exit(1);
            }
        };
        let c = backend.contract().clone();
        let obs = observation(&c);
        let ctx = CallContext::default();
        let threads = options.threads_per_session();
        let auto = if intra == 0 { " (auto)" } else { "" };
        println!("\nintra_threads = {threads}{auto}, spinning = {spinning}");
        if spinning && threads > 1 {
            println!(
                "  (the bare session and the backend's both spin here and compete for the cores:"
            );
            println!(
                "   why spinning is off by default in a process that also runs tokio and guidance)"
            );
        }

        let enc = time(iters, || {
            std::hint::black_box(c.encode(&obs).expect("encode"));
        });
        line("encode observation", &enc);

        // Bare ONNX Runtime on pre-built tensors, on this thread.
        let env = ort_environment(&LibrarySearch::from_process(None)).expect("ort");
        let bytes = std::fs::read(&model).expect("model");
        let mut session = Session::builder(env)
            .expect("builder")
            .with_intra_threads(threads)
            .expect("threads")
            .with_intra_op_spinning(spinning)
            .expect("spinning")
            .commit_from_memory(&bytes)
            .expect("session");
        let inputs = raw_inputs(&c, &obs);
        let mut raw_run = |opts: &RunOptions<HasSelectedOutputs>, output: &str| {
            let feed: Vec<(Cow<'_, str>, SessionInputValue<'_>)> =
                inputs.iter().map(|(n, v)| (Cow::from(n.as_str()), v.into())).collect();
            let out = session.run_with_options(feed, opts).expect("run");
            std::hint::black_box(
                out.get(output).expect("output").try_extract_tensor::<f32>().expect("f32").1[0],
            );
        };
        let share = |total: &Stats, bare: &Stats| {
            format!(
                "{:.1}% ({:+.1} us at p50)",
                100.0 * (1.0 - us(bare.p50) / us(total.p50)),
                us(total.p50) - us(bare.p50)
            )
        };

        // Interleaved: one bare run, one backend call, so both see the same machine load.
        let opts = RunOptions::new()
            .expect("opts")
            .with_outputs(OutputSelector::no_default().with("actions"));
        let (raw_predict, predict) = paired(
            iters,
            || raw_run(&opts, "actions"),
            || {
                rt.block_on(backend.predict(PredictRequest { observation: &obs, context: &ctx }))
                    .expect("predict");
            },
        );
        line("onnxruntime run (actions)", &raw_predict);
        line("backend predict", &predict);
        println!("  -> backend's own share of predict: {}", share(&predict, &raw_predict));

        if let Some(att) = &c.attention {
            let cameras: Vec<String> = c.cameras.iter().map(|c| c.name.clone()).collect();
            let layer = att.layers[att.layers.len() - 1];
            let opts = RunOptions::new()
                .expect("opts")
                .with_outputs(OutputSelector::no_default().with("attention"));
            let (raw_probe, probe) = paired(
                iters,
                || raw_run(&opts, "attention"),
                || {
                    let req = AttentionRequest {
                        observation: &obs,
                        layer,
                        cameras: &cameras,
                        per_head: false,
                        context: &ctx,
                    };
                    rt.block_on(backend.attention(req)).expect("probe");
                },
            );
            line("onnxruntime run (attention)", &raw_probe);
            line(&format!("backend probe (layer {layer}, {} cams)", cameras.len()), &probe);
            println!("  -> backend's own share of the probe: {}", share(&probe, &raw_probe));
        }
    }
    middleware_share(&rt, &model, iters.min(1000));
}
