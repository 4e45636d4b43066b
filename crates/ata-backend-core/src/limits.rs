//! Caps on every size a backend declares or returns, checked with checked arithmetic when
//! `Info` is read ([`BackendInfo::validate`](crate::BackendInfo::validate)) and on every
//! `Attention` and `Predict` reply, so no reply can make the middleware allocate more than
//! these bounds (docs/security.md lists them).

/// Most cameras a backend may declare.
pub const MAX_BACKEND_CAMERAS: usize = 64;
/// Longest camera, model or version name a backend may declare, bytes.
pub const MAX_NAME_BYTES: usize = 256;
/// Largest declared camera side, pixels.
pub const MAX_CAMERA_SIDE: u32 = 16_384;
/// Most image tokens (grid rows × columns) per camera (a 256 × 256 patch grid).
pub const MAX_GRID_TOKENS: u64 = 1 << 16;
/// Most decoder layers a backend may declare.
pub const MAX_LAYERS: u32 = 4096;
/// Most values in an action chunk (horizon × dim).
pub const MAX_ACTION_VALUES: u64 = 1 << 20;
/// Most attention heads in one camera's reply.
pub const MAX_HEADS: u32 = 1024;
/// Most values in one camera's attention reply (heads × rows × cols, 64 MiB of f32).
pub const MAX_ATTENTION_VALUES: u64 = 1 << 24;

/// Longest piece of client or backend input echoed in an error message, bytes.
pub const MAX_ECHO_BYTES: usize = 64;

/// `s` as `{:?}` prints it, cut to [`MAX_ECHO_BYTES`] of input (on a char boundary) with the
/// full length named when cut: error messages then stay short whatever they quote.
pub fn clip(s: &str) -> String {
    if s.len() <= MAX_ECHO_BYTES {
        return format!("{s:?}");
    }
    let mut end = MAX_ECHO_BYTES;
    while !s.is_char_boundary(end) {
        end -= 1;
    }
    format!("{:?}… ({} bytes)", &s[..end], s.len())
}

/// `message` cut to `max` bytes on a char boundary, with `…` when cut.
pub fn truncate_message(message: &str, max: usize) -> String {
    if message.len() <= max {
        return message.to_string();
    }
    let mut end = max.saturating_sub(3);
    while !message.is_char_boundary(end) {
        end -= 1;
    }
    format!("{}…", &message[..end])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn clips_long_input() {
        assert_eq!(clip("ab"), "\"ab\"");
        let long = "é".repeat(100);
        let c = clip(&long);
        assert!(c.len() < 90, "{c}");
        assert!(c.ends_with("(200 bytes)"), "{c}");
        assert_eq!(truncate_message("abcdef", 10), "abcdef");
        assert!(truncate_message(&"x".repeat(100), 10).len() <= 10);
    }
}
