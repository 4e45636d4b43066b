//! Arbitrary bytes as one wire image through the middleware's image path: the first byte
//! picks the encoding (raw RGB8, JPEG, PNG, or an invalid value), the next four the declared
//! width and height (u16 little-endian each), the rest is the payload. Decoding goes through
//! `image_from_proto`, which checks the pixel limit from the header before decoding.
#![no_main]

use ata_backend_grpc::DecodeLimits;
use ata_proto::convert::image_from_proto;
use ata_proto::v1 as pb;
use libfuzzer_sys::fuzz_target;

/// Pixel limit of the target: a decompression bomb must be refused before it allocates.
const MAX_PIXELS: u64 = 256 * 256;

static QUIET_CAUGHT_PANICS: std::sync::Once = std::sync::Once::new();

fuzz_target!(|data: &[u8]| {
    // A panic inside a codec crate is caught by `image_from_proto` (and answered as an error):
    // print it, but do not abort as libfuzzer-sys's hook would. A panic that escapes the
    // target still aborts (libfuzzer-sys catches it and aborts), so it is still a crash.
    QUIET_CAUGHT_PANICS.call_once(|| std::panic::set_hook(Box::new(|info| eprintln!("{info}"))));
    if data.len() < 5 {
        return;
    }
    let encoding = match data[0] % 4 {
        0 => pb::ImageEncoding::RawRgb8 as i32,
        1 => pb::ImageEncoding::Jpeg as i32,
        2 => pb::ImageEncoding::Png as i32,
        _ => i32::from(data[0]) - 200,
    };
    let width = u32::from(u16::from_le_bytes([data[1], data[2]]));
    let height = u32::from(u16::from_le_bytes([data[3], data[4]]));
    let image = pb::Image {
        encoding,
        width,
        height,
        data: bytes::Bytes::copy_from_slice(&data[5..]),
    };
    let limits = DecodeLimits { max_pixels: MAX_PIXELS, max_cameras: 8 };
    match image_from_proto(image, &limits) {
        Ok(rgb) => {
            let pixels = u64::from(rgb.width()) * u64::from(rgb.height());
            assert!(pixels > 0 && pixels <= MAX_PIXELS, "accepted {pixels} pixels");
            assert_eq!(rgb.data().len() as u64, pixels * 3);
        }
        Err(e) => assert!(!e.field.is_empty(), "an error names its field"),
    }
});
