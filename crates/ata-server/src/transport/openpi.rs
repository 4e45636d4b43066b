//! openpi's websocket protocol in front of the same sessions and guidance pipeline as the
//! gRPC `Act`: one websocket connection is one episode (steps counted from 0 on it).

use std::sync::Arc;
use std::time::Duration;

use ata_openpi::rmpv::Value;
use ata_openpi::{Opened, Policy, Reply};
use ata_proto::v1 as pb;

use crate::app::{ActCall, App, Episode};
use crate::error::{ServeError, code_label};
use crate::report::{StepReport, Strategy, whole_micros};
use crate::session::Session;
use crate::transport::decode::Decoder;

/// The [`Policy`] the openpi server runs: [`App`]'s episodes.
pub(crate) struct OpenpiBridge {
    pub(crate) app: Arc<App>,
    pub(crate) decoder: Arc<Decoder>,
}

fn message(e: &ServeError) -> String {
    format!("ata: {}: {e}", code_label(e.code()))
}

fn s(k: &str, v: Value) -> (Value, Value) {
    (Value::from(k), v)
}

fn micros(d: std::time::Duration) -> Value {
    Value::from(whole_micros(d))
}

/// What guidance did on one step, as the reply's `"ata"` entry.
fn report_value(episode_id: &str, r: &StepReport) -> Value {
    let strategies = r
        .strategies
        .iter()
        .map(|x| {
            Value::Map(vec![
                s("strategy", Value::from(x.strategy.name())),
                s("camera", Value::from(x.camera.as_str())),
                s("outcome", Value::from(x.outcome.label())),
                s("reason_code", Value::from(x.reason_code)),
                s("reason", Value::from(x.reason.as_str())),
            ])
        })
        .collect();
    let scheduled = r.plan.strategies().map(|x| Value::from(x.name())).collect();
    let t = &r.timings;
    Value::Map(vec![
        s("episode_id", Value::from(episode_id)),
        s("step", Value::from(r.step)),
        s("layer", Value::from(r.layer)),
        s("scheduled", Value::Array(scheduled)),
        s("attention_scheduled", Value::from(r.plan.fires(Strategy::Attention))),
        s("action_scheduled", Value::from(r.plan.fires(Strategy::Action))),
        s("attention_applied", Value::from(r.applied(Strategy::Attention))),
        s("action_applied", Value::from(r.applied(Strategy::Action))),
        s("strategies", Value::Array(strategies)),
        s(
            "timings_us",
            Value::Map(vec![
                s("decode", micros(t.decode)),
                s("probe", micros(t.probe)),
                s("mask", micros(t.mask)),
                s("predict", micros(t.predict)),
                s("total", micros(t.total)),
            ]),
        ),
    ])
}

#[async_trait::async_trait]
impl Policy for OpenpiBridge {
    type Episode = Arc<Session>;

    async fn open(&self) -> Result<Opened<Arc<Session>>, String> {
        let (info, _) = self.app.current().map_err(|e| message(&e))?;
        let session = self.app.start_episode(None);
        self.app.metrics.count("openpi.connect", &session);
        let session = session.map_err(|e| message(&e))?;
        let g = &session.guidance;
        let cameras: Vec<String> = info.cameras.iter().map(|c| c.name.clone()).collect();
        let metadata = Value::Map(vec![
            s("server", Value::from("ata")),
            s("version", Value::from(env!("CARGO_PKG_VERSION"))),
            s("episode_id", Value::from(session.id.as_str())),
            s("backend", Value::from(info.name.as_str())),
            s("cameras", Value::Array(cameras.iter().map(|c| Value::from(c.as_str())).collect())),
            s("action_dim", Value::from(info.action_dim)),
            s("action_horizon", Value::from(info.action_horizon)),
            s(
                "guided_cameras",
                Value::Array(g.cameras.iter().map(|c| Value::from(c.as_str())).collect()),
            ),
            s("guidance", Value::from(g.describe())),
        ]);
        Ok(Opened { episode: session, metadata, cameras })
    }

    async fn infer(
        &self,
        session: &mut Arc<Session>,
        observation: pb::Observation,
    ) -> Result<Reply, String> {
        let call = ActCall {
            episode: Episode::Open(session),
            step: None,
            overrides: None,
            observation: self.decoder.wire(observation),
        };
        let result = self.app.act(call).await;
        self.app.metrics.count("openpi.infer", &result);
        let output = result.map_err(|e| message(&e))?;
        let predict_ms = output.report.timings.predict.as_secs_f64() * 1e3;
        Ok(Reply {
            horizon: output.actions.horizon as usize,
            dim: output.actions.dim as usize,
            extra: vec![
                ("ata".into(), report_value(&session.id, &output.report)),
                ("policy_timing".into(), Value::Map(vec![s("infer_ms", Value::F64(predict_ms))])),
            ],
            actions: output.actions.values,
        })
    }

    async fn close(&self, session: Arc<Session>) {
        // Already gone when it was evicted for idling: nothing to do then.
        let _ = self.app.end_episode(&session.id);
    }

    fn healthy(&self) -> bool {
        self.app.current().is_ok() && self.app.metrics.backend_up.get() == 1
    }
}

/// Binds `openpi.listen` (when set) and serves openpi's protocol over `app` until shutdown.
/// Returns the bound address.
pub(crate) async fn start_openpi(
    app: &Arc<App>,
    decoder: &Arc<Decoder>,
    shutdown: tokio::sync::watch::Receiver<bool>,
) -> anyhow::Result<Option<std::net::SocketAddr>> {
    use anyhow::Context;
    let config = &app.config;
    let Some(addr) = config.openpi_addr()? else { return Ok(None) };
    let mapper = ata_openpi::Mapper::new(&config.openpi).map_err(anyhow::Error::msg)?;
    let token = config.auth_token()?.map(|t| Arc::from(t.into_bytes().into_boxed_slice()));
    if !addr.ip().is_loopback() {
        tracing::warn!(
            %addr,
            auth = token.is_some(),
            "the openpi websocket listens on a non-loopback address without TLS: put it \
             behind a TLS proxy or keep it on a trusted network"
        );
    }
    let listener = tokio::net::TcpListener::bind(addr)
        .await
        .with_context(|| format!("binding openpi.listen {addr}"))?;
    let bound = listener.local_addr()?;
    // One connection per episode; a websocket whose controller is quiet for the episode
    // idle TTL is closed like its episode.
    let listen = ata_openpi::ListenLimits {
        max_connections: config.max_episodes as usize,
        idle: Duration::from_secs(config.episode_idle_ttl_s.max(30)),
        ..ata_openpi::ListenLimits::HTTP
    };
    let options =
        ata_openpi::ServerOptions { max_message_bytes: config.max_message_bytes, token, listen };
    tracing::info!(
        addr = %bound, preset = %config.openpi.preset,
        cameras = ?mapper.cameras().iter().map(|c| (&c.key, &c.camera)).collect::<Vec<_>>(),
        state = ?mapper.states(), prompt = mapper.prompt_key(),
        "openpi websocket policy server listening"
    );
    let policy = Arc::new(OpenpiBridge { app: Arc::clone(app), decoder: Arc::clone(decoder) });
    tokio::spawn(ata_openpi::serve(listener, policy, Arc::new(mapper), options, shutdown));
    Ok(Some(bound))
}

#[cfg(test)]
mod tests {
    use crate::config::{Config, ServeArgs};

    #[test]
    fn openpi_and_view_settings_from_file_and_flags() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("ata.toml");
        std::fs::write(
            &path,
            "view_listen = \"127.0.0.1:8080\"\n[openpi]\nlisten = \"127.0.0.1:8000\"\n\
             [[openpi.cameras]]\nkey = \"observation/image\"\ncamera = \"front\"\n\
             [openpi.camera_params.front]\nfx = 1.0\nfy = 1.0\ncx = 0.0\ncy = 0.0\n\
             camera_to_world = [1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0]\n",
        )
        .unwrap();
        let args = ServeArgs {
            config: Some(path),
            openpi_preset: Some("droid".into()),
            ..Default::default()
        };
        let c = Config::load(&args).unwrap();
        assert_eq!(c.openpi_addr().unwrap().map(|a| a.port()), Some(8000));
        assert_eq!(c.view_addr().unwrap().map(|a| a.port()), Some(8080));
        assert_eq!(c.openpi.preset, "droid");
        assert_eq!(Config::from_toml(&c.to_toml().unwrap()).unwrap(), c);
        // Off by default; bad values name the key.
        let d = Config::default();
        assert_eq!((d.openpi_addr().unwrap(), d.view_addr().unwrap()), (None, None));
        let bad = Config { view_listen: "8080".into(), ..Config::default() };
        assert!(bad.validate().unwrap_err().to_string().starts_with("view_listen: bad address"));
        let mut bad = Config::default();
        bad.openpi.preset = "lerobot".into();
        assert!(bad.validate().unwrap_err().to_string().starts_with("openpi.preset"));
    }
}
