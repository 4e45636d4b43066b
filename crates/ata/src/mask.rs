//! `ata mask attention|action`: apply one guidance mask to an image file.
//!
//! Exit codes: 0 mask applied, 3 guidance not applicable (output = input), 2 malformed input.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use ata_guidance::{
    AttentionGrid, GuidanceError, Mask, MaskOutcome, RgbFrame, action_mask, attention_mask, blend,
};
use clap::{Args, Subcommand};
use ndarray::{Array2, ArrayD};
use ndarray_npy::{ReadNpyError, ReadNpyExt, WriteNpyExt};

use crate::scene::Scene;

/// Exit status when guidance did not apply to a well-formed input.
const EXIT_NOT_APPLICABLE: u8 = 3;
/// Exit status for malformed input.
const EXIT_BAD_INPUT: u8 = 2;

#[derive(Subcommand)]
pub enum MaskCommand {
    /// Attention-guided mask from an attention grid (.npy, (gh, gw) or (heads, gh, gw)).
    Attention {
        /// Attention grid: float32 or float64 .npy.
        #[arg(long)]
        attention: PathBuf,
        #[command(flatten)]
        io: MaskIo,
    },
    /// Action-guided mask from a scene description (camera, end-effector pose, cone).
    Action {
        /// Scene JSON: camera intrinsics/extrinsics, eef pose, z_depth, alpha_deg.
        #[arg(long)]
        scene: PathBuf,
        #[command(flatten)]
        io: MaskIo,
    },
}

#[derive(Args)]
pub struct MaskIo {
    /// Input frame as the model sees it (PNG or JPEG).
    #[arg(long)]
    image: PathBuf,
    /// Guided frame (PNG).
    #[arg(long)]
    out: PathBuf,
    /// Where to write the applied mask: float32 .npy of shape (H, W).
    #[arg(long)]
    mask_out: Option<PathBuf>,
    /// Background colour `R,G,B` (0..=255 each).
    #[arg(long, default_value = "128,128,128", value_parser = parse_bg)]
    bg: [u8; 3],
}

/// Runs a mask subcommand and maps its outcome to the documented exit codes.
pub fn run(cmd: MaskCommand) -> ExitCode {
    match execute(cmd) {
        Ok(None) => ExitCode::SUCCESS,
        Ok(Some(reason)) => {
            eprintln!("not applicable: {reason}");
            ExitCode::from(EXIT_NOT_APPLICABLE)
        }
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::from(EXIT_BAD_INPUT)
        }
    }
}

/// `Ok(None)` when a mask was applied, `Ok(Some(reason))` when guidance did not apply.
fn execute(cmd: MaskCommand) -> Result<Option<String>, GuidanceError> {
    let (io, outcome, frame) = match cmd {
        MaskCommand::Attention { attention, io } => {
            let grid = read_attention(&attention)?;
            let frame = read_image(&io.image)?;
            let outcome = attention_mask(&grid, frame.width(), frame.height())?;
            (io, outcome, frame)
        }
        MaskCommand::Action { scene, io } => {
            let text = std::fs::read_to_string(&scene)
                .map_err(|e| GuidanceError::new("scene", format!("{}: {e}", scene.display())))?;
            let scene = Scene::from_json(&text)?;
            let frame = read_image(&io.image)?;
            let outcome =
                action_mask(&scene.eef, &scene.cone, &scene.camera, frame.width(), frame.height())?;
            (io, outcome, frame)
        }
    };
    let (width, height) = (frame.width(), frame.height());
    match outcome {
        MaskOutcome::Applied(mask) => {
            let mut guided = frame;
            blend(&mut guided, &mask, io.bg)?;
            write_png(&io.out, &guided)?;
            write_mask(io.mask_out.as_deref(), &mask)?;
            Ok(None)
        }
        MaskOutcome::NotApplicable(reason) => {
            // Byte-for-byte the input: the frame passes unchanged.
            std::fs::copy(&io.image, &io.out)
                .map_err(|e| GuidanceError::new("out", format!("{}: {e}", io.out.display())))?;
            write_mask(io.mask_out.as_deref(), &Mask::ones(width, height))?;
            Ok(Some(reason.to_string()))
        }
    }
}

fn parse_bg(text: &str) -> Result<[u8; 3], String> {
    let parts: Vec<&str> = text.split(',').map(str::trim).collect();
    let [r, g, b] = parts.as_slice() else {
        return Err(format!("--bg: expected R,G,B with three integers 0..=255, got {text:?}"));
    };
    let channel = |s: &str| {
        s.parse::<u8>().map_err(|_| format!("--bg: channel {s:?} is not an integer in 0..=255"))
    };
    Ok([channel(r)?, channel(g)?, channel(b)?])
}

fn read_image(path: &Path) -> Result<RgbFrame, GuidanceError> {
    let img = image::ImageReader::open(path)
        .and_then(|r| r.with_guessed_format())
        .map_err(|e| GuidanceError::new("image", format!("{}: {e}", path.display())))?
        .decode()
        .map_err(|e| {
            GuidanceError::new("image", format!("{}: cannot decode: {e}", path.display()))
        })?
        .into_rgb8();
    let (w, h) = img.dimensions();
    RgbFrame::new(w, h, img.into_raw()).map_err(|e| e.within("image"))
}

fn read_attention(path: &Path) -> Result<AttentionGrid, GuidanceError> {
    let open = || {
        std::fs::File::open(path)
            .map_err(|e| GuidanceError::new("attention", format!("{}: {e}", path.display())))
    };
    let bad = |e: ReadNpyError| {
        GuidanceError::new(
            "attention",
            format!("{}: not a float32/float64 .npy: {e}", path.display()),
        )
    };
    match ArrayD::<f32>::read_npy(open()?) {
        Ok(a) => AttentionGrid::from_array(a.view()),
        Err(ReadNpyError::WrongDescriptor(_)) => ArrayD::<f64>::read_npy(open()?)
            .map_err(bad)
            .and_then(|a| AttentionGrid::from_array(a.view())),
        Err(e) => Err(bad(e)),
    }
}

fn write_png(path: &Path, frame: &RgbFrame) -> Result<(), GuidanceError> {
    image::save_buffer(
        path,
        frame.as_bytes(),
        frame.width(),
        frame.height(),
        image::ColorType::Rgb8,
    )
    .map_err(|e| GuidanceError::new("out", format!("{}: {e}", path.display())))
}

fn write_mask(path: Option<&Path>, mask: &Mask) -> Result<(), GuidanceError> {
    let Some(path) = path else { return Ok(()) };
    let shape = (mask.height() as usize, mask.width() as usize);
    let array = Array2::from_shape_vec(shape, mask.values().to_vec())
        .map_err(|e| GuidanceError::new("mask_out", e.to_string()))?;
    let file = std::fs::File::create(path)
        .map_err(|e| GuidanceError::new("mask_out", format!("{}: {e}", path.display())))?;
    array
        .write_npy(std::io::BufWriter::new(file))
        .map_err(|e| GuidanceError::new("mask_out", format!("{}: {e}", path.display())))
}
