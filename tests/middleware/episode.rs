//! Whole episodes through the middleware over loopback: guidance fires exactly on the
//! scheduled steps and the backend receives exactly the core's guided frame.
// Helpers outside `#[test]` functions assert with unwrap too.
#![allow(clippy::unwrap_used)]

use ata_backend_core::CallContext;
use ata_tests::*;
use tokio_stream::StreamExt;

fn overrides(freq: &str, action_step: i64) -> pb::GuidanceOverrides {
    pb::GuidanceOverrides {
        attention_freq: Some(freq.into()),
        action_step: Some(action_step),
        layer: Some(5),
        ..Default::default()
    }
}

/// Checks one step: the report matches the schedule, the backend got the guided `agentview`
/// frame and the untouched `wrist` frame, and the actions are the mock's for that observation.
fn check_step(
    mock: &ata_backend_mock::MockBackend,
    received: &ata_backend_mock::Received,
    sent: &pb::Observation,
    reply: &pb::ActResponse,
    step: u64,
    attention: bool,
    action: bool,
) {
    let report = reply.guidance.as_ref().unwrap();
    assert_eq!(report.step, step);
    assert_eq!(report.attention_scheduled, attention, "attention at step {step}");
    assert_eq!(report.action_scheduled, action, "action at step {step}");
    let expected_reports = usize::from(attention) + usize::from(action);
    assert_eq!(report.strategies.len(), expected_reports, "step {step}: {:?}", report.strategies);
    for s in &report.strategies {
        assert_eq!(s.camera, "agentview");
        assert_eq!(s.outcome, pb::Outcome::Applied as i32, "step {step}: {s:?}");
    }
    assert_eq!(received.context.step, step);
    let obs = decode(sent);
    let cone = default_cone();
    let guided = expected_frame(mock, &obs, "agentview", attention, action.then_some(&cone));
    let got = &received.observation.camera("agentview").unwrap().image;
    if attention || action {
        assert_ne!(got, &obs.camera("agentview").unwrap().image, "step {step}: frame unchanged");
    }
    assert!(
        got == &guided,
        "step {step}: the backend's frame differs from the core's guided frame"
    );
    assert_eq!(
        received.observation.camera("wrist").unwrap().image,
        obs.camera("wrist").unwrap().image
    );
    let expected = expected_actions(&with_frame(&obs, "agentview", guided));
    assert_eq!(reply.actions.as_ref().unwrap().values, expected, "step {step}: actions");
    assert_eq!(received.observation.instruction, sent.instruction);
}

#[tokio::test]
async fn unary_episode_guides_exactly_on_schedule() {
    let mock = mock();
    let mut h = start(test_config(), mock.clone()).await;
    let d = h.client.describe(pb::DescribeRequest {}).await.unwrap().into_inner();
    let backend = d.backend.unwrap();
    assert_eq!(backend.cameras.len(), 2);
    assert_eq!(backend.cameras[0].tokens.unwrap().grid_rows, 16);
    assert!(backend.supports_attention);

    // Freq = 3, i_act = 6: attention at 0, 3, 6; action at 6 (applied after attention).
    let start = pb::StartEpisodeRequest { overrides: Some(overrides("3", 6)) };
    let started = h.client.start_episode(start).await.unwrap().into_inner();
    let g = started.guidance.unwrap();
    assert_eq!((g.attention_freq.as_str(), g.action_step, g.layer), ("3", 6, 5));
    assert_eq!(g.cameras, vec!["agentview"]);
    assert_eq!((g.attention_map.as_str(), g.per_head), ("raw", false));
    assert_eq!(
        (g.tool_axis.as_slice(), g.background.as_slice()),
        (&[0.0, 0.0, 1.0][..], &ata_guidance::DEFAULT_BACKGROUND.map(u32::from)[..])
    );
    let id = started.episode_id;
    let mut sent = Vec::new();
    let mut replies = Vec::new();
    for i in 0..8u8 {
        let obs = observation(i);
        let r = pb::ActRequest {
            episode_id: id.clone(),
            observation: Some(obs.clone()),
            ..Default::default()
        };
        replies.push(h.client.act(r).await.unwrap().into_inner());
        sent.push(obs);
    }
    let received = mock.control().received();
    assert_eq!(received.len(), 8);
    assert_eq!(mock.control().attention_calls(), 3);
    for i in 0..8u64 {
        let k = i as usize;
        check_step(&mock, &received[k], &sent[k], &replies[k], i, i % 3 == 0, i == 6);
        assert_eq!(received[k].context.episode_id, id);
        let (attention, action) = (pb::Strategy::Attention as i32, pb::Strategy::Action as i32);
        let want: Vec<i32> = [(i % 3 == 0, attention), (i == 6, action)]
            .into_iter()
            .filter_map(|(on, s)| on.then_some(s))
            .collect();
        assert_eq!(replies[k].guidance.as_ref().unwrap().scheduled, want, "step {i}");
    }
    let end = h.client.end_episode(pb::EndEpisodeRequest { episode_id: id.clone() }).await.unwrap();
    let s = end.into_inner().summary.unwrap();
    assert_eq!((s.steps, s.guided_steps, s.attention_steps, s.action_steps), (8, 3, 3, 1));
    let per_strategy: Vec<(i32, u64)> =
        s.strategy_steps.iter().map(|x| (x.strategy, x.steps)).collect();
    assert_eq!(
        per_strategy,
        vec![(pb::Strategy::Attention as i32, 3), (pb::Strategy::Action as i32, 1)]
    );
    assert_eq!((s.fail_open, s.errors), (0, 0));
    let again = h.client.end_episode(pb::EndEpisodeRequest { episode_id: id }).await.unwrap_err();
    assert_eq!(again.code(), tonic::Code::NotFound);
    h.server.stop().await.unwrap();
}

#[tokio::test]
async fn stream_episode_guides_exactly_on_schedule() {
    let mock = mock();
    let mut h = start(test_config(), mock.clone()).await;
    let (tx, rx) = tokio::sync::mpsc::channel(8);
    let start = pb::StartEpisodeRequest { overrides: Some(overrides("2", 1)) };
    use pb::episode_request::Kind;
    tx.send(pb::EpisodeRequest { kind: Some(Kind::Start(start)) }).await.unwrap();
    let mut responses = h
        .client
        .episode(tokio_stream::wrappers::ReceiverStream::new(rx))
        .await
        .unwrap()
        .into_inner();
    let first = responses.next().await.unwrap().unwrap();
    let Some(pb::episode_response::Kind::Started(started)) = first.kind else {
        panic!("{first:?}")
    };
    let mut sent = Vec::new();
    let mut replies = Vec::new();
    for i in 0..5u8 {
        let obs = observation(40 + i);
        let act = pb::ActRequest { observation: Some(obs.clone()), ..Default::default() };
        tx.send(pb::EpisodeRequest { kind: Some(Kind::Act(act)) }).await.unwrap();
        let r = responses.next().await.unwrap().unwrap();
        let Some(pb::episode_response::Kind::Act(reply)) = r.kind else { panic!("{r:?}") };
        assert_eq!(reply.episode_id, started.episode_id);
        replies.push(reply);
        sent.push(obs);
    }
    // A bad step is answered in-band and the episode goes on.
    let mut bad = observation(0);
    bad.cameras[0].image.as_mut().unwrap().width = 100;
    let act = pb::ActRequest { observation: Some(bad), ..Default::default() };
    tx.send(pb::EpisodeRequest { kind: Some(Kind::Act(act)) }).await.unwrap();
    let r = responses.next().await.unwrap().unwrap();
    let Some(pb::episode_response::Kind::Error(e)) = r.kind else { panic!("{r:?}") };
    assert_eq!(e.code, tonic::Code::InvalidArgument as i32);
    assert!(e.message.contains("observation.cameras[0].image.data"), "{}", e.message);

    tx.send(pb::EpisodeRequest { kind: Some(Kind::End(pb::EndEpisodeRequest::default())) })
        .await
        .unwrap();
    let r = responses.next().await.unwrap().unwrap();
    let Some(pb::episode_response::Kind::Ended(ended)) = r.kind else { panic!("{r:?}") };
    let s = ended.summary.unwrap();
    assert_eq!((s.steps, s.attention_steps, s.action_steps, s.errors), (5, 3, 1, 1));
    assert!(responses.next().await.is_none(), "the stream ends after `ended`");

    let received = mock.control().received();
    assert_eq!(received.len(), 5);
    for i in 0..5u64 {
        let k = i as usize;
        check_step(&mock, &received[k], &sent[k], &replies[k], i, i % 2 == 0, i == 1);
    }
    h.server.stop().await.unwrap();
}

#[tokio::test]
async fn stream_without_start_uses_default_guidance() {
    let mut config = test_config();
    config.guidance.preset = "pi0fast-libero-object".into(); // L=12, Freq=inf, i_act=5
    let mock = mock();
    let mut h = start(config, mock.clone()).await;
    use pb::episode_request::Kind;
    let acts: Vec<_> = (0..7u8)
        .map(|i| pb::EpisodeRequest {
            kind: Some(Kind::Act(pb::ActRequest {
                observation: Some(observation(i)),
                ..Default::default()
            })),
        })
        .collect();
    let responses: Vec<_> = h
        .client
        .episode(tokio_stream::iter(acts))
        .await
        .unwrap()
        .into_inner()
        .collect::<Vec<_>>()
        .await;
    assert_eq!(responses.len(), 9, "started + 7 acts + ended");
    let mut attention = Vec::new();
    let mut action = Vec::new();
    for r in &responses[1..8] {
        let Some(pb::episode_response::Kind::Act(a)) = &r.as_ref().unwrap().kind else { panic!() };
        let g = a.guidance.as_ref().unwrap();
        assert_eq!(g.layer, 12);
        if g.attention_scheduled {
            attention.push(g.step);
        }
        if g.action_scheduled {
            action.push(g.step);
        }
    }
    assert_eq!((attention, action), (vec![0], vec![5]));
    let last = responses[8].as_ref().unwrap();
    assert!(matches!(last.kind, Some(pb::episode_response::Kind::Ended(_))));
    h.server.stop().await.unwrap();
}

#[tokio::test]
async fn stateless_mode_uses_the_client_step() {
    let mock = mock();
    let mut h = start(test_config(), mock.clone()).await;
    let steps = [0u64, 5, 7, 10, 12];
    for (k, &step) in steps.iter().enumerate() {
        let obs = observation(k as u8);
        let r = pb::ActRequest {
            episode_id: String::new(),
            observation: Some(obs.clone()),
            step: Some(step),
            overrides: Some(overrides("5", 12)),
        };
        let reply = h.client.act(r).await.unwrap().into_inner();
        assert_eq!(reply.episode_id, "");
        let received = mock.control().received();
        assert_eq!(received[k].context, CallContext { episode_id: String::new(), step });
        check_step(&mock, &received[k], &obs, &reply, step, step % 5 == 0, step == 12);
    }
    // Without a step there is nothing to schedule by.
    let r = pb::ActRequest { observation: Some(observation(0)), ..Default::default() };
    let e = h.client.act(r).await.unwrap_err();
    assert_eq!(e.code(), tonic::Code::InvalidArgument);
    assert!(e.message().starts_with("step:"), "{}", e.message());
    h.server.stop().await.unwrap();
}

#[tokio::test]
async fn png_and_jpeg_frames_are_decoded_before_the_policy() {
    let mock = mock();
    let mut h = start(test_config(), mock.clone()).await;
    let pixels = pattern(W, W, 9);
    for format in [image::ImageFormat::Png, image::ImageFormat::Jpeg] {
        let mut obs = observation(9);
        let img = encoded(W, W, pixels.clone(), format);
        let expected = match format {
            image::ImageFormat::Png => pixels.clone(),
            _ => image::load_from_memory(&img.data).unwrap().into_rgb8().into_raw(),
        };
        obs.cameras[0].image = Some(img);
        let r = pb::ActRequest { observation: Some(obs), step: Some(1), ..Default::default() };
        h.client.act(r).await.unwrap();
        let got = mock.control().received().pop().unwrap();
        assert_eq!(&got.observation.cameras[0].image.data()[..], &expected[..], "{format:?}");
    }
    h.server.stop().await.unwrap();
}

#[tokio::test]
async fn probe_failures_fail_open_or_closed() {
    let mock = mock();
    let mut config = test_config();
    config.guidance.attention_freq = Some("1".into());
    config.guidance.probe_budget_ms = 100;
    let mut h = start(config, mock.clone()).await;
    let ctl = mock.control();
    let act = |step: u64, fail_mode: pb::FailMode| pb::ActRequest {
        observation: Some(observation(step as u8)),
        step: Some(step),
        overrides: Some(pb::GuidanceOverrides {
            fail_mode: fail_mode as i32,
            ..Default::default()
        }),
        ..Default::default()
    };

    // Fail-open: the raw frame goes to the policy and the report says why.
    ctl.fail_next_attention(1, ata_backend_core::BackendError::Internal("probe crashed".into()));
    let reply = h.client.act(act(0, pb::FailMode::Open)).await.unwrap().into_inner();
    let s = &reply.guidance.unwrap().strategies[0];
    assert_eq!(
        (s.outcome, s.reason_code.as_str()),
        (pb::Outcome::FailedOpen as i32, "probe_error")
    );
    let got = ctl.received().pop().unwrap();
    assert_eq!(got.observation.cameras[0].image, decode(&observation(0)).cameras[0].image);

    // Past the budget.
    ctl.set_attention_delay(std::time::Duration::from_secs(30));
    let reply = h.client.act(act(1, pb::FailMode::Open)).await.unwrap().into_inner();
    assert_eq!(reply.guidance.unwrap().strategies[0].reason_code, "probe_timeout");
    let e = h.client.act(act(2, pb::FailMode::Closed)).await.unwrap_err();
    assert_eq!(e.code(), tonic::Code::DeadlineExceeded, "{}", e.message());
    assert!(e.message().contains("budget of 100 ms"), "{}", e.message());
    ctl.set_attention_delay(std::time::Duration::ZERO);

    // Fail-closed passes the backend's error class through.
    ctl.fail_next_attention(1, ata_backend_core::BackendError::Unavailable("gone".into()));
    let e = h.client.act(act(3, pb::FailMode::Closed)).await.unwrap_err();
    assert_eq!(e.code(), tonic::Code::Unavailable);

    let metrics = http_get(h.server.metrics_addr.unwrap(), "/metrics").await;
    assert!(metrics.contains("ata_fail_open_total{reason=\"probe_error\"} 1"), "{metrics}");
    assert!(metrics.contains("ata_fail_open_total{reason=\"probe_timeout\"} 1"), "{metrics}");
    h.server.stop().await.unwrap();
}

#[tokio::test]
async fn backend_without_attention_fails_open_or_closed() {
    let mock =
        mock_with(ata_backend_mock::MockConfig { supports_attention: false, ..Default::default() });
    let mut config = test_config();
    config.guidance.attention_freq = Some("once".into());
    let mut h = start(config, mock.clone()).await;
    let r =
        pb::ActRequest { observation: Some(observation(0)), step: Some(0), ..Default::default() };
    let reply = h.client.act(r.clone()).await.unwrap().into_inner();
    let s = &reply.guidance.unwrap().strategies[0];
    assert_eq!(s.reason_code, "attention_unsupported");
    let closed = pb::ActRequest {
        overrides: Some(pb::GuidanceOverrides {
            fail_mode: pb::FailMode::Closed as i32,
            ..Default::default()
        }),
        ..r
    };
    let e = h.client.act(closed).await.unwrap_err();
    assert_eq!(e.code(), tonic::Code::FailedPrecondition, "{}", e.message());
    h.server.stop().await.unwrap();
}

#[tokio::test]
async fn action_guidance_not_applicable_is_reported() {
    let mock = mock();
    let mut h = start(test_config(), mock.clone()).await;
    let mut obs = observation(1);
    obs.cameras[0].params = None;
    let over = pb::GuidanceOverrides { action_step: Some(0), ..Default::default() };
    let r = pb::ActRequest {
        observation: Some(obs),
        step: Some(0),
        overrides: Some(over.clone()),
        ..Default::default()
    };
    let g = h.client.act(r).await.unwrap().into_inner().guidance.unwrap();
    assert_eq!(g.strategies[0].reason_code, "no_camera_params");
    // The gripper behind the camera (above it): not applicable, frame passes unchanged.
    let mut obs = observation(1);
    obs.state.as_mut().unwrap().eef.as_mut().unwrap().position.as_mut().unwrap().z = 2.0;
    let r = pb::ActRequest {
        observation: Some(obs.clone()),
        step: Some(0),
        overrides: Some(over),
        ..Default::default()
    };
    let g = h.client.act(r).await.unwrap().into_inner().guidance.unwrap();
    assert_eq!(g.strategies[0].outcome, pb::Outcome::NotApplicable as i32);
    assert_eq!(g.strategies[0].reason_code, "behind_camera");
    let got = mock.control().received().pop().unwrap();
    assert_eq!(got.observation.cameras[0].image, decode(&obs).cameras[0].image);
    h.server.stop().await.unwrap();
}

#[tokio::test]
async fn peak_attention_map_is_what_reaches_the_policy() {
    let mock = mock();
    let mut config = test_config();
    config.guidance.attention_map =
        ata_guidance::AttentionMap::Peaks { count: 1, sigma: 1.5, min_ratio: 0.0 };
    let mut h = start(config, mock.clone()).await;
    let start = pb::StartEpisodeRequest { overrides: Some(overrides("1", -1)) };
    let id = h.client.start_episode(start).await.unwrap().into_inner().episode_id;
    let sent = observation(3);
    let r =
        pb::ActRequest { episode_id: id, observation: Some(sent.clone()), ..Default::default() };
    let reply = h.client.act(r).await.unwrap().into_inner();
    let strategies = reply.guidance.unwrap().strategies;
    assert_eq!(strategies.len(), 1);
    let d = h.client.describe(pb::DescribeRequest {}).await.unwrap().into_inner();
    assert_eq!(d.default_guidance.unwrap().attention_map, "peak:1.5");
    assert_eq!(strategies[0].outcome, pb::Outcome::Applied as i32);
    let obs = decode(&sent);
    let map = ata_guidance::AttentionMap::Peaks { count: 1, sigma: 1.5, min_ratio: 0.0 };
    let want = expected_frame_with(&mock, &obs, "agentview", Some(map), None);
    let raw = expected_frame(&mock, &obs, "agentview", true, None);
    let received = mock.control().received();
    let got = &received[0].observation.camera("agentview").unwrap().image;
    assert!(got == &want, "the backend's frame is not the peak-map guided frame");
    assert!(got != &raw, "the peak map must differ from the raw map's mask");
    h.server.stop().await.unwrap();
}
