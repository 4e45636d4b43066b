//! Every bad-input class gets its status code and a message that names the field.
// The mutation table is test data built outside `#[test]` functions.
#![allow(clippy::unwrap_used)]

use ata_tests::*;
use tonic::Code;

type Mutate = Box<dyn Fn(&mut pb::Observation)>;

fn cases() -> Vec<(&'static str, Mutate, &'static str)> {
    vec![
        (
            "wrong byte count",
            Box::new(|o| {
                let img = o.cameras[0].image.as_mut().unwrap();
                img.data = img.data.slice(..img.data.len() - 1);
            }),
            "observation.cameras[0].image.data: expected 150528 bytes",
        ),
        (
            "image size the backend does not take",
            Box::new(|o| {
                o.cameras[0].image = Some(raw(100, 50, pattern(100, 50, 0)));
            }),
            "observation.cameras[0].image: frame is 100x50 but the backend expects 224x224",
        ),
        (
            "zero width",
            Box::new(|o| {
                o.cameras[0].image.as_mut().unwrap().width = 0;
            }),
            "observation.cameras[0].image.width",
        ),
        (
            "unspecified encoding",
            Box::new(|o| {
                o.cameras[1].image.as_mut().unwrap().encoding = 0;
            }),
            "observation.cameras[1].image.encoding",
        ),
        (
            "unknown encoding value",
            Box::new(|o| {
                o.cameras[1].image.as_mut().unwrap().encoding = 42;
            }),
            "observation.cameras[1].image.encoding",
        ),
        (
            "corrupt JPEG",
            Box::new(|o| {
                let img = o.cameras[0].image.as_mut().unwrap();
                img.encoding = pb::ImageEncoding::Jpeg as i32;
                img.data = bytes::Bytes::from_static(b"\xff\xd8 not really a jpeg");
            }),
            "observation.cameras[0].image.data: not a valid JPEG",
        ),
        (
            "PNG whose size disagrees with width/height",
            Box::new(|o| {
                let mut img = encoded(W, W, pattern(W, W, 1), image::ImageFormat::Png);
                img.width = 200;
                o.cameras[0].image = Some(img);
            }),
            "observation.cameras[0].image.width: declared 200x0 but the file is 224x224",
        ),
        (
            "frame over the pixel limit",
            Box::new(|o| {
                o.cameras[0].image = Some(raw(300, 300, pattern(300, 300, 0)));
            }),
            "observation.cameras[0].image.size: 300x300 = 90000 pixels exceeds the limit of 60000",
        ),
        (
            "NaN position",
            Box::new(|o| {
                let eef = o.state.as_mut().unwrap().eef.as_mut().unwrap();
                eef.position.as_mut().unwrap().y = f64::NAN;
            }),
            "observation.state.eef.position: must be finite",
        ),
        (
            "zero quaternion",
            Box::new(|o| {
                let eef = o.state.as_mut().unwrap().eef.as_mut().unwrap();
                eef.orientation =
                    Some(pb::eef_pose::Orientation::Quaternion(pb::Quaternion::default()));
            }),
            "observation.state.eef.quaternion: norm",
        ),
        (
            "no orientation",
            Box::new(|o| {
                o.state.as_mut().unwrap().eef.as_mut().unwrap().orientation = None;
            }),
            "observation.state.eef.orientation: is required",
        ),
        (
            "infinite gripper",
            Box::new(|o| {
                o.state.as_mut().unwrap().gripper = vec![0.0, f32::INFINITY];
            }),
            "observation.state.gripper[1]: must be finite",
        ),
        (
            "fx <= 0",
            Box::new(|o| {
                let p = o.cameras[0].params.as_mut().unwrap();
                p.intrinsics.as_mut().unwrap().fx = -3.0;
            }),
            "observation.cameras[0].params.intrinsics.fx: must be > 0, got -3",
        ),
        (
            "no intrinsics",
            Box::new(|o| {
                o.cameras[0].params.as_mut().unwrap().intrinsics = None;
            }),
            "observation.cameras[0].params.intrinsics: is required",
        ),
        (
            "non-rigid pose",
            Box::new(|o| {
                o.cameras[0].params.as_mut().unwrap().camera_to_world[0] = 2.0;
            }),
            "observation.cameras[0].params.camera_to_world: not rigid",
        ),
        (
            "short pose",
            Box::new(|o| {
                o.cameras[0].params.as_mut().unwrap().camera_to_world.truncate(12);
            }),
            "observation.cameras[0].params.camera_to_world: expected 16 values",
        ),
        (
            "unknown image transform",
            Box::new(|o| {
                o.cameras[0].params.as_mut().unwrap().image_transform = 9;
            }),
            "observation.cameras[0].params.image_transform",
        ),
        (
            "unknown camera",
            Box::new(|o| {
                o.cameras[1].name = "ceiling".into();
            }),
            "observation.cameras[1].name: unknown camera \"ceiling\"; the backend has: agentview, wrist",
        ),
        (
            "duplicate camera",
            Box::new(|o| {
                o.cameras[1].name = "agentview".into();
            }),
            "observation.cameras[1].name: camera \"agentview\" appears more than once",
        ),
        (
            "no camera name",
            Box::new(|o| {
                o.cameras[0].name.clear();
            }),
            "observation.cameras[0].name: is required",
        ),
        (
            "no cameras",
            Box::new(|o| {
                o.cameras.clear();
            }),
            "observation.cameras: at least one camera frame is required",
        ),
    ]
}

#[tokio::test]
async fn every_bad_input_is_invalid_argument_naming_the_field() {
    let mock = mock();
    let mut config = test_config();
    config.max_pixels = 60_000;
    let mut h = start(config, mock.clone()).await;
    for (what, mutate, message) in cases() {
        let mut obs = observation(3);
        mutate(&mut obs);
        let r = pb::ActRequest { observation: Some(obs), step: Some(0), ..Default::default() };
        let e = h.client.act(r).await.unwrap_err();
        assert_eq!(e.code(), Code::InvalidArgument, "{what}: {}", e.message());
        assert!(e.message().starts_with(message), "{what}: got {:?}", e.message());
    }
    let e = h.client.act(pb::ActRequest { step: Some(0), ..Default::default() }).await.unwrap_err();
    assert_eq!((e.code(), e.message()), (Code::InvalidArgument, "observation: is required"));
    assert_eq!(mock.control().predict_calls(), 0, "no bad input reached the policy");

    // The server survived all of it.
    let ok =
        pb::ActRequest { observation: Some(observation(3)), step: Some(0), ..Default::default() };
    h.client.act(ok).await.unwrap();
    let metrics = http_get(h.server.metrics_addr.unwrap(), "/metrics").await;
    let n = cases().len() + 1;
    let line = format!("ata_requests_total{{code=\"INVALID_ARGUMENT\",method=\"Act\"}} {n}");
    assert!(metrics.contains(&line), "{line} not in\n{metrics}");
    h.server.stop().await.unwrap();
}

#[tokio::test]
async fn sessions_not_found_cap_and_bad_overrides() {
    let mut config = test_config();
    config.max_episodes = 2;
    let mut h = start(config, mock()).await;
    let obs = Some(observation(0));

    let r = pb::ActRequest {
        episode_id: "nope".into(),
        observation: obs.clone(),
        ..Default::default()
    };
    let e = h.client.act(r).await.unwrap_err();
    assert_eq!(e.code(), Code::NotFound);
    assert!(e.message().starts_with("episode_id: unknown episode \"nope\""), "{}", e.message());
    let e = h
        .client
        .end_episode(pb::EndEpisodeRequest { episode_id: "nope".into() })
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::NotFound);

    let bad = |o: pb::GuidanceOverrides| pb::StartEpisodeRequest { overrides: Some(o) };
    for (o, message) in [
        (
            pb::GuidanceOverrides { preset: Some("openvla-mars".into()), ..Default::default() },
            "overrides.preset: unknown preset \"openvla-mars\"",
        ),
        (
            pb::GuidanceOverrides {
                attention_freq: Some("1".into()),
                layer: Some(40),
                ..Default::default()
            },
            "overrides.layer: layer 40 out of range: the backend has 32 layers",
        ),
        (
            pb::GuidanceOverrides { attention_freq: Some("-2".into()), ..Default::default() },
            "overrides.attention_freq",
        ),
        (
            pb::GuidanceOverrides {
                cameras: Some(pb::CameraList { names: vec!["top".into()] }),
                ..Default::default()
            },
            "overrides.cameras[0]: unknown camera \"top\"",
        ),
        (
            pb::GuidanceOverrides { alpha_deg: Some(0.0), ..Default::default() },
            "overrides.alpha_deg",
        ),
        (
            pb::GuidanceOverrides { blur: Some("often".into()), ..Default::default() },
            "overrides.blur",
        ),
    ] {
        let e = h.client.start_episode(bad(o)).await.unwrap_err();
        assert_eq!(e.code(), Code::InvalidArgument, "{message}");
        assert!(e.message().starts_with(message), "got {:?}", e.message());
    }

    let a = h.client.start_episode(pb::StartEpisodeRequest::default()).await.unwrap().into_inner();
    h.client.start_episode(pb::StartEpisodeRequest::default()).await.unwrap();
    let e = h.client.start_episode(pb::StartEpisodeRequest::default()).await.unwrap_err();
    assert_eq!(e.code(), Code::ResourceExhausted);
    assert!(
        e.message().starts_with("max_episodes: 2 episodes are open, the limit is 2"),
        "{}",
        e.message()
    );

    // Overrides belong to StartEpisode in session mode.
    let r = pb::ActRequest {
        episode_id: a.episode_id.clone(),
        observation: obs,
        overrides: Some(pb::GuidanceOverrides::default()),
        ..Default::default()
    };
    let e = h.client.act(r).await.unwrap_err();
    assert!(
        e.message().starts_with("overrides: only allowed in stateless mode"),
        "{}",
        e.message()
    );

    h.client.end_episode(pb::EndEpisodeRequest { episode_id: a.episode_id }).await.unwrap();
    h.client.start_episode(pb::StartEpisodeRequest::default()).await.unwrap();
    h.server.stop().await.unwrap();
}

#[tokio::test]
async fn malformed_streams_end_with_invalid_argument() {
    let mut h = start(test_config(), mock()).await;
    use pb::episode_request::Kind;
    use tokio_stream::StreamExt;
    let empty = vec![pb::EpisodeRequest { kind: None }];
    let mut s = h.client.episode(tokio_stream::iter(empty)).await.unwrap().into_inner();
    let e = s.next().await.unwrap().unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument);
    assert!(e.message().starts_with("kind:"), "{}", e.message());

    let twice = vec![
        pb::EpisodeRequest { kind: Some(Kind::Start(pb::StartEpisodeRequest::default())) },
        pb::EpisodeRequest { kind: Some(Kind::Start(pb::StartEpisodeRequest::default())) },
    ];
    let mut s = h.client.episode(tokio_stream::iter(twice)).await.unwrap().into_inner();
    assert!(s.next().await.unwrap().is_ok());
    let e = s.next().await.unwrap().unwrap_err();
    assert!(e.message().starts_with("start: only allowed as the first message"), "{}", e.message());
    h.server.stop().await.unwrap();
}
