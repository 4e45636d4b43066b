//! The live view's store: for each open episode, the latest frame, the latest attention and
//! action masks, the latest guided frame, the step, the instruction and the guidance counters
//! (served over HTTP by `transport::live_view_http`).
//!
//! Off by default (`view_listen = "off"`): then the pipeline keeps nothing. When on, each
//! successful step records its step and report; the pixels (the frame received, the frame the
//! policy saw, the masks as 8-bit gray) are copied into buffers recycled from the previous
//! capture, at most every [`CAPTURE_INTERVAL`] per kind and camera, so the pipeline's own
//! buffers are freed as without the view. PNG encoding happens only when the page asks for an
//! image. At most [`MAX_EPISODES`] episodes are kept (the least recently updated is dropped),
//! so memory stays bounded (a few 100 kB per camera).
//! Episodes appear under their [view id](LiveView::view_id), never their episode id.

use std::collections::{BTreeMap, HashMap};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use ata_backend_core::RgbImage;
use ata_guidance::{Mask, StepPlan};
use serde_json::{Value, json};

use crate::report::{StepReport, Strategy};

/// Most episodes whose snapshot is kept.
pub const MAX_EPISODES: usize = 32;

/// Pixels of one kind (frame, attention mask, action mask) are copied at most this often per
/// camera: the page polls twice a second, and the pipeline stays as fast as without the view.
pub const CAPTURE_INTERVAL: Duration = Duration::from_millis(100);

/// With [`MAX_EPISODES`] kept, a new episode takes the place of one not updated for this long.
pub const STALE_AFTER: Duration = Duration::from_secs(5);

/// One guided camera of one step, as the pipeline hands it over.
pub struct CameraCapture {
    /// Camera name.
    pub camera: String,
    /// The frame as received.
    pub frame: RgbImage,
    /// The guided frame the policy saw, when guidance changed `frame`.
    pub seen: Option<RgbImage>,
    /// Masks applied on this step.
    pub masks: Vec<(Strategy, Mask)>,
}

/// An image kept by the view: its own pixels (so the pipeline's buffers are freed and reused
/// as without the view), recycled from one capture to the next when no reader holds them.
#[derive(Clone)]
struct Kept {
    width: u32,
    height: u32,
    step: u64,
    pixels: Arc<Vec<u8>>,
}

impl Kept {
    /// Overwrites `slot` with `bytes` (reusing its buffer when possible).
    fn store(
        slot: &mut Option<Kept>,
        width: u32,
        height: u32,
        step: u64,
        bytes: impl Fn(&mut Vec<u8>),
    ) {
        let mut pixels = match slot.take() {
            Some(k) => k.pixels,
            None => Arc::new(Vec::new()),
        };
        match Arc::get_mut(&mut pixels) {
            Some(v) => {
                v.clear();
                bytes(v);
            }
            None => {
                let mut v = Vec::new();
                bytes(&mut v);
                pixels = Arc::new(v);
            }
        }
        *slot = Some(Kept { width, height, step, pixels });
    }
}

fn rgb(slot: &mut Option<Kept>, image: &RgbImage, step: u64) {
    Kept::store(slot, image.width(), image.height(), step, |v| v.extend_from_slice(image.data()));
}

fn gray(slot: &mut Option<Kept>, mask: &Mask, step: u64) {
    Kept::store(slot, mask.width(), mask.height(), step, |v| {
        v.extend(mask.values().iter().map(|x| (x.clamp(0.0, 1.0) * 255.0).round() as u8));
    });
}

#[derive(Default)]
struct CameraSnap {
    frame: Option<Kept>,
    guided: Option<Kept>,
    attention: Option<Kept>,
    action: Option<Kept>,
    frame_at: Option<Instant>,
    guided_at: Option<Instant>,
    attention_at: Option<Instant>,
    action_at: Option<Instant>,
}

/// Whether a capture last made at `at` may be replaced at `now`.
fn due(at: Option<Instant>, now: Instant) -> bool {
    at.is_none_or(|t| now.saturating_duration_since(t) >= CAPTURE_INTERVAL)
}

/// The longest instruction kept per episode, bytes (longer ones are cut at a character).
const MAX_INSTRUCTION_BYTES: usize = 256;

fn prefix(s: &str, max: usize) -> &str {
    let mut end = s.len().min(max);
    while !s.is_char_boundary(end) {
        end -= 1;
    }
    &s[..end]
}

struct Snapshot {
    step: u64,
    instruction: String,
    seq: u64,
    updated: Instant,
    report: Value,
    report_at: Option<Instant>,
    cameras: BTreeMap<String, CameraSnap>,
}

/// The latest snapshot of each episode.
pub struct LiveView {
    episodes: Mutex<HashMap<String, Snapshot>>,
    started: Instant,
    /// Keys of the view ids (random per process, see [`LiveView::view_id`]).
    ids: std::hash::RandomState,
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

fn report_json(report: &StepReport) -> Value {
    let strategies: Vec<Value> = report
        .strategies
        .iter()
        .map(|s| {
            json!({"strategy": s.strategy.name(), "camera": s.camera,
                   "outcome": s.outcome.label(), "reason": s.reason})
        })
        .collect();
    json!({
        "step": report.step,
        "scheduled": report.plan.strategies().map(Strategy::name).collect::<Vec<_>>(),
        "attention_scheduled": report.plan.fires(Strategy::Attention),
        "action_scheduled": report.plan.fires(Strategy::Action),
        "blur_scheduled": report.plan.fires(Strategy::Blur),
        "layer": report.layer,
        "strategies": strategies,
        "total_us": report.timings.total.as_micros() as u64,
    })
}

impl Default for LiveView {
    fn default() -> Self {
        Self::new()
    }
}

impl LiveView {
    /// An empty view.
    pub fn new() -> Self {
        Self {
            episodes: Mutex::new(HashMap::new()),
            started: Instant::now(),
            ids: std::hash::RandomState::new(),
        }
    }

    /// The id the page shows for `episode_id`: SipHash-1-3 of it under 128 random bits drawn
    /// when the server starts, as 16 hex digits. It names the episode on the page and in its
    /// image URLs but is not its episode id, so reading the page does not let anyone act on
    /// or end another controller's episode.
    pub fn view_id(&self, episode_id: &str) -> String {
        use std::hash::BuildHasher;
        format!("{:016x}", self.ids.hash_one(episode_id))
    }

    /// Stores step `report.step` of `episode_id` (stateless calls, with an empty id, are not
    /// kept). The step every time; the report and the pixels of each kind at most every
    /// [`CAPTURE_INTERVAL`] per camera (a mask or guided frame is taken whenever the previous
    /// one of its kind is older than that, so rare ones are never missed). With
    /// [`MAX_EPISODES`] kept, a new episode replaces one idle for [`STALE_AFTER`], else it is
    /// not shown.
    pub fn record(
        &self,
        episode_id: &str,
        instruction: &str,
        report: &StepReport,
        captures: Vec<CameraCapture>,
    ) {
        if episode_id.is_empty() {
            return;
        }
        let step = report.step;
        let now = Instant::now();
        let mut map = lock(&self.episodes);
        if !map.contains_key(episode_id) {
            if map.len() >= MAX_EPISODES {
                let stale = map
                    .iter()
                    .filter(|(_, s)| now.saturating_duration_since(s.updated) >= STALE_AFTER)
                    .min_by_key(|(_, s)| s.updated)
                    .map(|(k, _)| k.clone());
                match stale {
                    Some(k) => {
                        map.remove(&k);
                    }
                    None => return,
                }
            }
            let snap = Snapshot {
                step,
                instruction: String::new(),
                seq: 0,
                updated: now,
                report: Value::Null,
                report_at: None,
                cameras: BTreeMap::new(),
            };
            map.insert(episode_id.to_string(), snap);
        }
        let Some(snap) = map.get_mut(episode_id) else { return };
        snap.step = step;
        let instruction = prefix(instruction, MAX_INSTRUCTION_BYTES);
        if snap.instruction != instruction {
            snap.instruction = instruction.to_string();
        }
        snap.seq += 1;
        snap.updated = now;
        if due(snap.report_at, now) {
            snap.report_at = Some(now);
            snap.report = report_json(report);
        }
        for c in captures {
            let cam = match snap.cameras.get_mut(&c.camera) {
                Some(cam) => cam,
                None => snap.cameras.entry(c.camera).or_default(),
            };
            let guided = c.seen.is_some() && due(cam.guided_at, now);
            if guided || due(cam.frame_at, now) {
                cam.frame_at = Some(now);
                rgb(&mut cam.frame, &c.frame, step);
            }
            if let (true, Some(seen)) = (guided, &c.seen) {
                cam.guided_at = Some(now);
                rgb(&mut cam.guided, seen, step);
            }
            for (strategy, mask) in &c.masks {
                let (slot, at) = match strategy {
                    Strategy::Attention => (&mut cam.attention, &mut cam.attention_at),
                    Strategy::Action => (&mut cam.action, &mut cam.action_at),
                    Strategy::Blur => continue,
                };
                if due(*at, now) {
                    *at = Some(now);
                    gray(slot, mask, step);
                }
            }
        }
    }

    /// Whether a step of `episode_id` with `plan` would have pixels to capture (the pipeline
    /// keeps its frames and masks for [`LiveView::record`] only then): a new episode with room
    /// for it, or a kind whose last capture is older than [`CAPTURE_INTERVAL`].
    pub fn wants(&self, episode_id: &str, plan: &StepPlan) -> bool {
        if episode_id.is_empty() {
            return false;
        }
        let now = Instant::now();
        let map = lock(&self.episodes);
        let Some(snap) = map.get(episode_id) else {
            return map.len() < MAX_EPISODES
                || map.values().any(|s| now.saturating_duration_since(s.updated) >= STALE_AFTER);
        };
        if snap.cameras.is_empty() {
            return true;
        }
        let guided = plan.any();
        snap.cameras.values().any(|c| {
            due(c.frame_at, now)
                || (guided && due(c.guided_at, now))
                || (plan.fires(Strategy::Attention) && due(c.attention_at, now))
                || (plan.fires(Strategy::Action) && due(c.action_at, now))
        })
    }

    /// Forgets `episode_id` (it ended).
    pub fn remove(&self, episode_id: &str) {
        lock(&self.episodes).remove(episode_id);
    }

    /// Episodes kept.
    pub fn len(&self) -> usize {
        lock(&self.episodes).len()
    }

    /// Whether no episode is kept.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The JSON of `/api/episodes`; `summary` gives an open episode's counters (`None`: the
    /// episode is gone and its snapshot is dropped).
    pub fn json(&self, summary: impl Fn(&str) -> Option<Value>) -> Value {
        let mut map = lock(&self.episodes);
        map.retain(|id, _| summary(id).is_some());
        let mut episodes: Vec<(String, &String, &Snapshot)> =
            map.iter().map(|(id, s)| (self.view_id(id), id, s)).collect();
        episodes.sort_by(|a, b| a.0.cmp(&b.0));
        let step = |k: &Option<Kept>| k.as_ref().map(|k| k.step);
        let list: Vec<Value> = episodes
            .into_iter()
            .map(|(view_id, id, s)| {
                let cameras: Vec<Value> = s
                    .cameras
                    .iter()
                    .map(|(name, c)| {
                        json!({
                            "name": name,
                            "width": c.frame.as_ref().map_or(0, |k| k.width),
                            "height": c.frame.as_ref().map_or(0, |k| k.height),
                            "frame_step": step(&c.frame),
                            "attention_step": step(&c.attention),
                            "action_step": step(&c.action),
                            "guided_step": step(&c.guided),
                        })
                    })
                    .collect();
                json!({
                    "id": view_id,
                    "step": s.step,
                    "instruction": s.instruction,
                    "seq": s.seq,
                    "age_ms": s.updated.elapsed().as_millis() as u64,
                    "counters": summary(id),
                    "last": s.report,
                    "cameras": cameras,
                })
            })
            .collect();
        json!({"uptime_s": self.started.elapsed().as_secs(), "episodes": list})
    }

    /// The PNG of one image of the snapshot of the episode whose [view id](Self::view_id)
    /// (or episode id) is `view_id`, or `None` when there is none.
    pub fn png(&self, view_id: &str, camera: &str, kind: &str) -> Option<Vec<u8>> {
        // Take a handle under the lock; encode outside it.
        let (kept, color) = {
            let map = lock(&self.episodes);
            // The episode id works too: whoever has it may act on the episode anyway.
            let snap = match map.get(view_id) {
                Some(snap) => snap,
                None => map.iter().find(|(id, _)| self.view_id(id) == view_id)?.1,
            };
            let cam = snap.cameras.get(camera)?;
            match kind {
                "frame" => (cam.frame.clone()?, image::ExtendedColorType::Rgb8),
                "guided" => (cam.guided.clone()?, image::ExtendedColorType::Rgb8),
                "attention" => (cam.attention.clone()?, image::ExtendedColorType::L8),
                "action" => (cam.action.clone()?, image::ExtendedColorType::L8),
                _ => return None,
            }
        };
        encode_png(kept.width, kept.height, &kept.pixels, color)
    }
}

fn encode_png(w: u32, h: u32, data: &[u8], color: image::ExtendedColorType) -> Option<Vec<u8>> {
    use image::ImageEncoder;
    use image::codecs::png::{CompressionType, FilterType, PngEncoder};
    let mut out = Vec::new();
    PngEncoder::new_with_quality(&mut out, CompressionType::Fast, FilterType::Adaptive)
        .write_image(data, w, h, color)
        .ok()?;
    Some(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::report::{Outcome, StrategyReport, Timings};

    fn report(step: u64) -> StepReport {
        StepReport {
            step,
            plan: ata_guidance::StepPlan::default(),
            layer: 3,
            strategies: vec![StrategyReport {
                strategy: Strategy::Attention,
                camera: "front".into(),
                outcome: Outcome::Applied,
                reason_code: "",
                reason: String::new(),
            }],
            timings: Timings::default(),
        }
    }

    fn image(v: u8) -> RgbImage {
        RgbImage::new(4, 2, vec![v; 24]).unwrap()
    }

    #[test]
    fn keeps_the_latest_snapshot_and_encodes_on_request() {
        let view = LiveView::new();
        let mask = Mask::new(4, 2, vec![0.0, 0.5, 1.0, 1.0, 0.0, 0.0, 0.25, 1.0]).unwrap();
        view.record(
            "ep",
            "pick up the bowl",
            &report(0),
            vec![CameraCapture {
                camera: "front".into(),
                frame: image(10),
                seen: Some(image(20)),
                masks: vec![(Strategy::Attention, mask)],
            }],
        );
        let plain = |step: u64, v: u8| {
            view.record(
                "ep",
                "pick up the bowl",
                &report(step),
                vec![CameraCapture {
                    camera: "front".into(),
                    frame: image(v),
                    seen: None,
                    masks: vec![],
                }],
            )
        };
        // Within CAPTURE_INTERVAL: the step moves on, the pixels are not copied again.
        plain(1, 30);
        let j = view.json(|_| Some(json!({"steps": 2})));
        assert_eq!(j["episodes"][0]["step"].as_u64(), Some(1));
        assert_eq!(j["episodes"][0]["cameras"][0]["frame_step"].as_u64(), Some(0));
        std::thread::sleep(CAPTURE_INTERVAL);
        plain(2, 30);
        let j = view.json(|_| Some(json!({"steps": 3})));
        let ep = &j["episodes"][0];
        assert_eq!((ep["step"].as_u64(), ep["seq"].as_u64()), (Some(2), Some(3)));
        let cam = &ep["cameras"][0];
        assert_eq!(cam["frame_step"].as_u64(), Some(2));
        assert_eq!(cam["attention_step"].as_u64(), Some(0), "the latest mask stays");
        assert_eq!(cam["guided_step"].as_u64(), Some(0));
        assert!(cam["action_step"].is_null());
        let ep = view.view_id("ep");
        assert_ne!(ep, "ep");
        assert!(view.png("ep", "front", "frame").is_some(), "its controller may use the id");
        let png = view.png(&ep, "front", "frame").unwrap();
        let decoded = image::load_from_memory(&png).unwrap().to_rgb8();
        assert_eq!(
            (decoded.width(), decoded.height(), decoded.get_pixel(0, 0).0),
            (4, 2, [30, 30, 30])
        );
        let m = image::load_from_memory(&view.png(&ep, "front", "attention").unwrap())
            .unwrap()
            .to_luma8();
        assert_eq!(m.as_raw(), &vec![0, 128, 255, 255, 0, 0, 64, 255]);
        assert_eq!(
            image::load_from_memory(&view.png(&ep, "front", "guided").unwrap())
                .unwrap()
                .to_rgb8()
                .get_pixel(0, 0)
                .0,
            [20; 3]
        );
        assert!(view.png(&ep, "front", "action").is_none());
        assert!(view.png(&ep, "nope", "frame").is_none());
        assert!(view.png(&ep, "front", "other").is_none());
        // Ended episodes are dropped; stateless calls are not kept.
        assert_eq!(view.json(|_| None)["episodes"].as_array().map(Vec::len), Some(0));
        view.record("", "pick up the bowl", &report(0), vec![]);
        assert!(view.is_empty());
    }

    #[test]
    fn wants_pixels_only_when_a_capture_is_due() {
        let view = LiveView::new();
        let attention = StepPlan::NONE.with(Strategy::Attention, true);
        let action = StepPlan::NONE.with(Strategy::Action, true);
        assert!(view.wants("ep", &StepPlan::default()), "a new episode");
        assert!(!view.wants("", &attention), "stateless calls are not shown");
        let mask = Mask::ones(4, 2);
        let capture = |masks| CameraCapture {
            camera: "front".into(),
            frame: image(1),
            seen: Some(image(2)),
            masks,
        };
        view.record(
            "ep",
            "pick up the bowl",
            &report(0),
            vec![capture(vec![(Strategy::Attention, mask.clone())])],
        );
        assert!(!view.wants("ep", &StepPlan::default()), "frame captured just now");
        assert!(!view.wants("ep", &attention), "attention mask captured just now");
        assert!(view.wants("ep", &action), "no action mask yet: a rare mask is never skipped");
        std::thread::sleep(CAPTURE_INTERVAL);
        assert!(view.wants("ep", &StepPlan::default()));
    }

    #[test]
    fn memory_is_bounded() {
        let view = LiveView::new();
        for i in 0..(MAX_EPISODES + 5) {
            view.record(&format!("ep{i}"), "pick up the bowl", &report(0), vec![]);
        }
        assert_eq!(view.len(), MAX_EPISODES);
        let shown = view.json(|_| Some(json!({})));
        let ids: Vec<&str> =
            shown["episodes"].as_array().unwrap().iter().filter_map(|e| e["id"].as_str()).collect();
        let ep0 = view.view_id("ep0");
        assert!(ids.contains(&ep0.as_str()), "active episodes are not displaced by newer ones");
        assert!(!ids.contains(&view.view_id(&format!("ep{MAX_EPISODES}")).as_str()));
        view.remove("ep0");
        assert_eq!(view.len(), MAX_EPISODES - 1);
        view.record("new", "pick up the bowl", &report(0), vec![]);
        assert_eq!(view.len(), MAX_EPISODES);
    }
}
