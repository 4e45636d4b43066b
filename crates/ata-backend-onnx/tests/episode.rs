//! A whole episode through the real middleware (`ata_server::start`, gRPC on loopback) with
//! the ONNX backend behind it: attention guidance fires on the scheduled steps from the ONNX
//! model's own attention, action guidance at `i_act`, and each reply carries the model's
//! actions for exactly the guided frame the guidance core computes.
#![allow(clippy::unwrap_used)]

mod common;

use std::sync::Arc;

use ata_backend_core::{
    AttentionRequest, Backend, CallContext, Observation, PredictRequest, RgbImage,
};
use ata_backend_grpc::DecodeLimits;
use ata_backend_onnx::{OnnxBackend, OnnxOptions};
use ata_guidance::{
    ActionCone, DEFAULT_BACKGROUND, MaskOutcome, action_mask, attention_mask, blend,
};
use ata_proto::convert::observation_from_proto;
use ata_proto::v1 as pb;
use ata_server::Config;
use bytes::Bytes;
use common::testdata;
use pb::ata_service_client::AtaServiceClient;
use tonic::transport::{Channel, Endpoint};

const LAYER: u32 = 2;

fn config() -> Config {
    let mut c = Config {
        listen: "127.0.0.1:0".parse().unwrap(),
        metrics_listen: "127.0.0.1:0".into(),
        health_interval_ms: 50,
        ..Config::default()
    };
    c.guidance.preset = "none".into();
    c
}

async fn client(addr: std::net::SocketAddr) -> AtaServiceClient<Channel> {
    let channel = Endpoint::from_shared(format!("http://{addr}")).unwrap().connect().await.unwrap();
    AtaServiceClient::new(channel)
}

fn pattern(w: u32, h: u32, seed: u8) -> Vec<u8> {
    let mut v = Vec::with_capacity((w * h * 3) as usize);
    for r in 0..h {
        for c in 0..w {
            v.push((r * 7 + c * 3 + u32::from(seed) * 11) as u8);
            v.push((r * 5 + u32::from(seed) * 3) as u8);
            v.push((c * 11 + r) as u8);
        }
    }
    v
}

fn raw(w: u32, h: u32, data: Vec<u8>) -> pb::Image {
    pb::Image {
        encoding: pb::ImageEncoding::RawRgb8 as i32,
        width: w,
        height: h,
        data: Bytes::from(data),
    }
}

/// `agentview` (64x64, an overhead camera 1 m above the table, f = 57 px) and `wrist`
/// (32x32), an instruction, the end-effector pose (tool axis turned to world +x) and gripper.
fn observation(seed: u8) -> pb::Observation {
    pb::Observation {
        cameras: vec![
            pb::CameraFrame {
                name: "agentview".into(),
                image: Some(raw(64, 64, pattern(64, 64, seed))),
                params: Some(pb::CameraParams {
                    intrinsics: Some(pb::Intrinsics { fx: 57.0, fy: 57.0, cx: 32.0, cy: 32.0 }),
                    camera_to_world: vec![
                        1.0, 0.0, 0.0, 0.0, //
                        0.0, -1.0, 0.0, 0.0, //
                        0.0, 0.0, -1.0, 1.0, //
                        0.0, 0.0, 0.0, 1.0,
                    ],
                    image_transform: pb::ImageTransform::None as i32,
                }),
            },
            pb::CameraFrame {
                name: "wrist".into(),
                image: Some(raw(32, 32, pattern(32, 32, seed ^ 0x5a))),
                params: None,
            },
        ],
        instruction: "put the red block on the plate".into(),
        state: Some(pb::RobotState {
            eef: Some(pb::EefPose {
                position: Some(pb::Vec3 { x: 0.05, y: 0.02, z: 0.3 }),
                orientation: Some(pb::eef_pose::Orientation::AxisAngle(pb::Vec3 {
                    x: 0.0,
                    y: std::f64::consts::FRAC_PI_2,
                    z: 0.0,
                })),
            }),
            gripper: vec![0.04, -0.04],
            ..Default::default()
        }),
    }
}

/// The actions the middleware must return: the ONNX model's attention at `LAYER` on the
/// unguided frame, then the default action cone, blended with the guidance core, then predict.
async fn expected_actions(
    b: &OnnxBackend,
    obs: &Observation,
    attention: bool,
    action: bool,
) -> Vec<f32> {
    let ctx = CallContext::default();
    let cam = obs.camera("agentview").unwrap();
    let (w, h) = (cam.image.width(), cam.image.height());
    let mut frame = cam.image.to_frame().unwrap();
    if attention {
        let cams = vec!["agentview".to_string()];
        let req = AttentionRequest {
            observation: obs,
            layer: LAYER,
            cameras: &cams,
            per_head: false,
            context: &ctx,
        };
        let att = b.attention(req).await.unwrap();
        let grid = att[0].grid(&b.backend_info().cameras[0].tokens).unwrap();
        match attention_mask(&grid, w, h).unwrap() {
            MaskOutcome::Applied(m) => blend(&mut frame, &m, DEFAULT_BACKGROUND).unwrap(),
            MaskOutcome::NotApplicable(n) => panic!("attention not applicable: {n}"),
        }
    }
    if action {
        let cone = ActionCone::along_z(0.1).unwrap();
        let eef = obs.state.eef.as_ref().unwrap();
        match action_mask(eef, &cone, cam.camera.as_ref().unwrap(), w, h).unwrap() {
            MaskOutcome::Applied(m) => blend(&mut frame, &m, DEFAULT_BACKGROUND).unwrap(),
            MaskOutcome::NotApplicable(n) => panic!("action not applicable: {n}"),
        }
    }
    let mut guided = obs.clone();
    guided.camera_mut("agentview").unwrap().image = RgbImage::from_frame(frame);
    b.predict(PredictRequest { observation: &guided, context: &ctx }).await.unwrap().values
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_episode_is_guided_on_schedule_by_the_onnx_model() {
    // The server is configured exactly like `ata serve --backend onnx:PATH`; a second instance
    // of the same model computes the expected actions.
    let mut served = config();
    served.backend = format!("onnx:{}", testdata("tiny_vla.onnx").display());
    let server_backend = ata_server::backend_from_config(&served).unwrap();
    let server = ata_server::start(served, server_backend).await.unwrap();
    let backend =
        Arc::new(OnnxBackend::load(testdata("tiny_vla.onnx"), &OnnxOptions::default()).unwrap());
    let mut c = client(server.addr).await;
    let d = c.describe(pb::DescribeRequest {}).await.unwrap().into_inner().backend.unwrap();
    assert_eq!((d.name.as_str(), d.num_layers, d.cameras.len()), ("ata-tiny-vla", 3, 2));
    assert!(d.supports_attention);

    // Freq = 3, i_act = 4: attention at steps 0 and 3, action at 4.
    let overrides = pb::GuidanceOverrides {
        attention_freq: Some("3".into()),
        action_step: Some(4),
        layer: Some(LAYER),
        ..Default::default()
    };
    let started = c
        .start_episode(pb::StartEpisodeRequest { overrides: Some(overrides) })
        .await
        .unwrap()
        .into_inner();
    let id = started.episode_id;
    for step in 0..6u64 {
        let sent = observation(step as u8);
        let r = pb::ActRequest {
            episode_id: id.clone(),
            observation: Some(sent.clone()),
            ..Default::default()
        };
        let reply = c.act(r).await.unwrap().into_inner();
        let report = reply.guidance.as_ref().unwrap();
        let (attention, action) = (step % 3 == 0, step == 4);
        assert_eq!(
            (report.step, report.attention_scheduled, report.action_scheduled),
            (step, attention, action)
        );
        assert_eq!(
            report.strategies.len(),
            usize::from(attention) + usize::from(action),
            "{report:?}"
        );
        for s in &report.strategies {
            assert_eq!(s.camera, "agentview");
            assert_eq!(s.outcome, pb::Outcome::Applied as i32, "step {step}: {s:?}");
        }
        let obs = observation_from_proto(sent, &DecodeLimits::default()).unwrap();
        let want = expected_actions(&backend, &obs, attention, action).await;
        let got = &reply.actions.as_ref().unwrap().values;
        assert_eq!(got.len(), 28);
        let diff = common::max_abs_diff(got, &want);
        assert!(diff <= 1e-6, "step {step}: actions differ by {diff:e}");
        if attention || action {
            let plain = expected_actions(&backend, &obs, false, false).await;
            assert!(
                common::max_abs_diff(got, &plain) > 1e-6,
                "step {step}: guidance changed nothing"
            );
        }
    }
    let s = c
        .end_episode(pb::EndEpisodeRequest { episode_id: id })
        .await
        .unwrap()
        .into_inner()
        .summary
        .unwrap();
    assert_eq!(
        (s.steps, s.attention_steps, s.action_steps, s.fail_open, s.errors),
        (6, 2, 1, 0, 0)
    );
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_model_without_attention_fails_open_or_closed() {
    let backend = Arc::new(
        OnnxBackend::load(testdata("tiny_vla_noattn.onnx"), &OnnxOptions::default()).unwrap(),
    );
    let mut config = config();
    config.guidance.attention_freq = Some("once".into());
    let server = ata_server::start(config, backend).await.unwrap();
    let mut c = client(server.addr).await;
    let obs = pb::Observation {
        cameras: vec![pb::CameraFrame {
            name: "front".into(),
            image: Some(raw(32, 32, pattern(32, 32, 1))),
            params: None,
        }],
        ..observation(0)
    };
    let r = pb::ActRequest { observation: Some(obs), step: Some(0), ..Default::default() };
    let reply = c.act(r.clone()).await.unwrap().into_inner();
    assert_eq!(reply.actions.unwrap().values.len(), 28);
    assert_eq!(reply.guidance.unwrap().strategies[0].reason_code, "attention_unsupported");
    let closed = pb::ActRequest {
        overrides: Some(pb::GuidanceOverrides {
            fail_mode: pb::FailMode::Closed as i32,
            ..Default::default()
        }),
        ..r
    };
    let e = c.act(closed).await.unwrap_err();
    assert_eq!(e.code(), tonic::Code::FailedPrecondition, "{}", e.message());
    server.stop().await.unwrap();
}
