//! The gRPC codec of every `ata.v1` service (client and server): prost, preceded by a scan of
//! the wire bytes that bounds how many entries the repeated and map fields that decode into
//! one allocation each may hold. prost materialises a whole message before any handler sees
//! it, and an empty `CameraFrame` is 2 bytes on the wire but ~300 in memory: without the scan
//! a 4 MiB `Act` of 2M empty frames cost 586 MiB. The scan allocates nothing and visits each
//! byte at most once per nesting level it descends into (at most 4).

use std::marker::PhantomData;

use prost::Message;
use prost::bytes::Buf;
use tonic::Status;
use tonic::codec::{BufferSettings, Codec, DecodeBuf, Decoder};

use crate::v1 as pb;

/// Most entries accepted on the wire in each repeated message, string or map field the scan
/// checks (`observation.cameras`, `state.extra`, `overrides.cameras.names`, the camera lists
/// of `AttentionRequest`, `AttentionResponse` and `BackendInfo`). The handlers' own limits
/// (e.g. `max_cameras`, at most this) apply after decoding, with their own messages.
pub const MAX_WIRE_ENTRIES: usize = 256;

/// One step of a scan: count field `field` (at most [`MAX_WIRE_ENTRIES`]) or descend into the
/// sub-message in field `field`.
enum Rule {
    Count(u32, &'static str),
    Nested(u32, &'static [Rule]),
}

const STATE: &[Rule] = &[Rule::Count(4, "state.extra")];
const OBSERVATION: &[Rule] = &[Rule::Count(1, "cameras"), Rule::Nested(3, STATE)];
const OVERRIDES: &[Rule] = &[Rule::Nested(5, &[Rule::Count(1, "overrides.cameras.names")])];
const ACT: &[Rule] = &[Rule::Nested(2, OBSERVATION), Rule::Nested(4, OVERRIDES)];
const START: &[Rule] = &[Rule::Nested(1, OVERRIDES)];
const EPISODE: &[Rule] = &[Rule::Nested(1, START), Rule::Nested(2, ACT)];
const PREDICT: &[Rule] = &[Rule::Nested(1, OBSERVATION)];
const ATTENTION: &[Rule] = &[Rule::Nested(1, OBSERVATION), Rule::Count(3, "cameras")];
const ATTENTION_REPLY: &[Rule] = &[Rule::Count(1, "cameras")];
const INFO_REPLY: &[Rule] = &[Rule::Count(4, "cameras")];

/// Reads one varint; `None` when the buffer ends or it runs past 10 bytes.
fn varint(buf: &mut &[u8]) -> Option<u64> {
    let mut v = 0u64;
    for i in 0..10 {
        let (&b, rest) = buf.split_first()?;
        *buf = rest;
        v |= u64::from(b & 0x7f) << (7 * i);
        if b < 0x80 {
            return Some(v);
        }
    }
    None
}

fn take<'a>(buf: &mut &'a [u8], n: u64) -> Option<&'a [u8]> {
    let n = usize::try_from(n).ok().filter(|&n| n <= buf.len())?;
    let (head, rest) = buf.split_at(n);
    *buf = rest;
    Some(head)
}

/// The next field: its number and, for length-delimited ones, the payload. Groups are
/// skipped whole. `None` at the end or on malformed bytes (prost then reports those).
fn next_field<'a>(buf: &mut &'a [u8]) -> Option<(u32, Option<&'a [u8]>)> {
    let key = varint(buf)?;
    let field = u32::try_from(key >> 3).ok()?;
    match key & 7 {
        0 => varint(buf).map(|_| (field, None)),
        1 => take(buf, 8).map(|_| (field, None)),
        2 => {
            let n = varint(buf)?;
            take(buf, n).map(|p| (field, Some(p)))
        }
        3 => {
            let mut depth = 1u32;
            while depth > 0 {
                let key = varint(buf)?;
                match key & 7 {
                    0 => drop(varint(buf)?),
                    1 => drop(take(buf, 8)?),
                    2 => {
                        let n = varint(buf)?;
                        take(buf, n)?;
                    }
                    3 => depth += 1,
                    4 => depth -= 1,
                    5 => drop(take(buf, 4)?),
                    _ => return None,
                }
            }
            Some((field, None))
        }
        5 => take(buf, 4).map(|_| (field, None)),
        _ => None,
    }
}

/// Counts the entries `rules` name in `buf` (summed over every occurrence of the enclosing
/// messages, as prost merges them); the name of the first field past the limit.
fn scan(
    mut buf: &[u8],
    rules: &'static [Rule],
    counts: &mut Vec<(&'static str, usize)>,
) -> Result<(), &'static str> {
    while let Some((field, payload)) = next_field(&mut buf) {
        for rule in rules {
            match *rule {
                Rule::Count(f, name) if f == field => {
                    let slot = match counts.iter().position(|(n, _)| *n == name) {
                        Some(i) => i,
                        None => {
                            counts.push((name, 0));
                            counts.len() - 1
                        }
                    };
                    counts[slot].1 += 1;
                    if counts[slot].1 > MAX_WIRE_ENTRIES {
                        return Err(name);
                    }
                }
                Rule::Nested(f, inner) if f == field => {
                    if let Some(p) = payload {
                        scan(p, inner, counts)?;
                    }
                }
                _ => {}
            }
        }
    }
    Ok(())
}

/// A message type's wire check, run on its encoded bytes before prost decodes them.
pub trait WireLimits {
    /// `Err` with the status to answer when `bytes` hold more entries than allowed.
    fn check_wire(bytes: &[u8]) -> Result<(), Status>;
}

fn check(bytes: &[u8], rules: &'static [Rule], prefix: &str, reply: bool) -> Result<(), Status> {
    let mut counts = Vec::new();
    scan(bytes, rules, &mut counts).map_err(|name| {
        let what = format!(
            "{prefix}{name}: more than {MAX_WIRE_ENTRIES} entries (the wire limit, checked \
             before decoding)"
        );
        if reply {
            Status::internal(format!("malformed reply: {what}"))
        } else {
            Status::invalid_argument(what)
        }
    })
}

macro_rules! limits {
    ($($t:ty => $rules:expr, $prefix:expr, $reply:expr;)*) => {$(
        impl WireLimits for $t {
            fn check_wire(bytes: &[u8]) -> Result<(), Status> {
                check(bytes, $rules, $prefix, $reply)
            }
        }
    )*};
}

macro_rules! unchecked {
    ($($t:ty),* $(,)?) => {$(
        impl WireLimits for $t {
            fn check_wire(_: &[u8]) -> Result<(), Status> {
                Ok(())
            }
        }
    )*};
}

limits! {
    pb::ActRequest => ACT, "", false;
    pb::EpisodeRequest => EPISODE, "", false;
    pb::StartEpisodeRequest => START, "", false;
    pb::PredictRequest => PREDICT, "observation.", false;
    pb::AttentionRequest => ATTENTION, "", false;
    pb::AttentionResponse => ATTENTION_REPLY, "Attention reply ", true;
    pb::BackendInfo => INFO_REPLY, "Info reply ", true;
}

// Small fixed-shape messages, and replies only controllers decode.
unchecked!(
    pb::DescribeRequest,
    pb::DescribeResponse,
    pb::StartEpisodeResponse,
    pb::ActResponse,
    pb::EpisodeResponse,
    pb::EndEpisodeRequest,
    pb::EndEpisodeResponse,
    pb::InfoRequest,
    pb::PredictResponse,
);

/// [`tonic_prost::ProstCodec`] with [`WireLimits::check_wire`] before each decode.
#[derive(Debug, Clone)]
pub struct BoundedCodec<T, U>(PhantomData<(T, U)>);

impl<T, U> Default for BoundedCodec<T, U> {
    fn default() -> Self {
        Self(PhantomData)
    }
}

impl<T, U> Codec for BoundedCodec<T, U>
where
    T: Message + Send + 'static,
    U: Message + Default + WireLimits + Send + 'static,
{
    type Encode = T;
    type Decode = U;
    type Encoder = tonic_prost::ProstEncoder<T>;
    type Decoder = BoundedDecoder<U>;

    fn encoder(&mut self) -> Self::Encoder {
        tonic_prost::ProstEncoder::new(BufferSettings::default())
    }

    fn decoder(&mut self) -> Self::Decoder {
        BoundedDecoder(PhantomData)
    }
}

/// The decoder of [`BoundedCodec`].
#[derive(Debug, Clone)]
pub struct BoundedDecoder<U>(PhantomData<U>);

impl<U: Message + Default + WireLimits> Decoder for BoundedDecoder<U> {
    type Item = U;
    type Error = Status;

    fn decode(&mut self, buf: &mut DecodeBuf<'_>) -> Result<Option<U>, Status> {
        let decoded = if buf.chunk().len() == buf.remaining() {
            U::check_wire(buf.chunk())?;
            U::decode(buf)
        } else {
            let bytes = buf.copy_to_bytes(buf.remaining());
            U::check_wire(&bytes)?;
            U::decode(bytes)
        };
        decoded.map(Some).map_err(|e| Status::internal(e.to_string()))
    }

    fn buffer_settings(&self) -> BufferSettings {
        BufferSettings::default()
    }
}

/// Runs `T`'s wire check, then decodes (for transports other than gRPC, e.g. IPC).
pub fn decode_checked<T: Message + Default + WireLimits>(bytes: &[u8]) -> Result<T, Status> {
    T::check_wire(bytes)?;
    T::decode(bytes).map_err(|e| Status::internal(e.to_string()))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn act_with(cameras: usize) -> Vec<u8> {
        let obs = pb::Observation {
            cameras: vec![pb::CameraFrame::default(); cameras],
            ..Default::default()
        };
        pb::ActRequest { observation: Some(obs), ..Default::default() }.encode_to_vec()
    }

    #[test]
    fn counts_repeated_entries_before_decoding() {
        assert!(pb::ActRequest::check_wire(&act_with(MAX_WIRE_ENTRIES)).is_ok());
        let e = pb::ActRequest::check_wire(&act_with(MAX_WIRE_ENTRIES + 1)).unwrap_err();
        assert_eq!(e.code(), tonic::Code::InvalidArgument);
        assert!(e.message().starts_with("cameras: more than 256"), "{}", e.message());
        // Split over two copies of `observation` (prost merges them): still counted together.
        let mut two = act_with(200);
        two.extend(act_with(200));
        assert!(pb::ActRequest::check_wire(&two).is_err());
        let names = pb::CameraList { names: vec![String::new(); 300] };
        let overrides = pb::GuidanceOverrides { cameras: Some(names), ..Default::default() };
        let start = pb::EpisodeRequest {
            kind: Some(pb::episode_request::Kind::Start(pb::StartEpisodeRequest {
                overrides: Some(overrides),
            })),
        };
        let e = pb::EpisodeRequest::check_wire(&start.encode_to_vec()).unwrap_err();
        assert!(e.message().contains("overrides.cameras.names"), "{}", e.message());
        let reply = pb::AttentionResponse { cameras: vec![Default::default(); 1000] };
        let e = pb::AttentionResponse::check_wire(&reply.encode_to_vec()).unwrap_err();
        assert_eq!(e.code(), tonic::Code::Internal);
    }

    #[test]
    fn malformed_bytes_are_left_to_prost() {
        for bytes in [&[0xff_u8; 12][..], &[0x0a, 0x05, 0x01], &[0x0b, 0x0a, 0x00], &[]] {
            assert!(pb::ActRequest::check_wire(bytes).is_ok());
        }
        // A group skipped whole: entries inside it are not fields of the message.
        let mut grouped = vec![0x1b]; // field 3, start group
        grouped.extend(act_with(300));
        grouped.push(0x1c); // field 3, end group
        assert!(pb::ActRequest::check_wire(&grouped).is_ok());
    }
}
