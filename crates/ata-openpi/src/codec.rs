//! openpi's msgpack encoding of numpy arrays (`openpi_client/msgpack_numpy.py`).
//!
//! An array is a msgpack map with binary keys
//! `{b"__ndarray__": True, b"data": <bin: arr.tobytes()>, b"dtype": <str: arr.dtype.str>,
//! b"shape": <array of ints>}`; a numpy scalar is
//! `{b"__npgeneric__": True, b"data": <number>, b"dtype": <str>}`. Everything else is plain
//! msgpack (Python `dict` → map with string keys, `str` → str, `bytes` → bin). Keys are
//! accepted as bin or str (older msgpack packs `bytes` as str).

use rmpv::{Value, ValueRef};

/// A malformed value: which field, what is wrong.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CodecError {
    /// The observation key (path) of the value.
    pub field: String,
    /// What is wrong with it.
    pub message: String,
}

impl std::fmt::Display for CodecError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}: {}", self.field, self.message)
    }
}

impl std::error::Error for CodecError {}

fn err(field: &str, message: impl Into<String>) -> CodecError {
    CodecError { field: field.to_string(), message: message.into() }
}

/// Element type of an array (numpy's `dtype.kind` + item size).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Dtype {
    /// `bool`.
    Bool,
    /// `uint8`.
    U8,
    /// `int8`.
    I8,
    /// `uint16`.
    U16,
    /// `int16`.
    I16,
    /// `uint32`.
    U32,
    /// `int32`.
    I32,
    /// `uint64`.
    U64,
    /// `int64`.
    I64,
    /// `float16`.
    F16,
    /// `float32`.
    F32,
    /// `float64`.
    F64,
}

impl Dtype {
    /// Parses numpy's `dtype.str` (`"|u1"`, `"<f4"`, `">i8"`, ...); returns the type and
    /// whether it is big-endian.
    pub fn parse(s: &str) -> Option<(Self, bool)> {
        let b = s.as_bytes();
        if b.len() < 3 {
            return None;
        }
        let big = match b[0] {
            b'<' | b'|' | b'=' => false,
            b'>' => true,
            _ => return None,
        };
        let t = match &s[1..] {
            "b1" => Self::Bool,
            "u1" => Self::U8,
            "i1" => Self::I8,
            "u2" => Self::U16,
            "i2" => Self::I16,
            "u4" => Self::U32,
            "i4" => Self::I32,
            "u8" => Self::U64,
            "i8" => Self::I64,
            "f2" => Self::F16,
            "f4" => Self::F32,
            "f8" => Self::F64,
            _ => return None,
        };
        Some((t, big))
    }

    /// Bytes per element.
    pub fn size(self) -> usize {
        match self {
            Self::Bool | Self::U8 | Self::I8 => 1,
            Self::U16 | Self::I16 | Self::F16 => 2,
            Self::U32 | Self::I32 | Self::F32 => 4,
            Self::U64 | Self::I64 | Self::F64 => 8,
        }
    }

    /// Whether it is a floating-point type.
    pub fn is_float(self) -> bool {
        matches!(self, Self::F16 | Self::F32 | Self::F64)
    }

    /// numpy's name of the type.
    pub fn name(self) -> &'static str {
        match self {
            Self::Bool => "bool",
            Self::U8 => "uint8",
            Self::I8 => "int8",
            Self::U16 => "uint16",
            Self::I16 => "int16",
            Self::U32 => "uint32",
            Self::I32 => "int32",
            Self::U64 => "uint64",
            Self::I64 => "int64",
            Self::F16 => "float16",
            Self::F32 => "float32",
            Self::F64 => "float64",
        }
    }
}

/// A numpy array borrowed from a decoded message (C order).
#[derive(Debug, Clone, PartialEq)]
pub struct NdArray<'a> {
    /// Element type.
    pub dtype: Dtype,
    /// Stored big-endian.
    pub big_endian: bool,
    /// Dimensions.
    pub shape: Vec<usize>,
    /// `prod(shape) * dtype.size()` bytes.
    pub data: &'a [u8],
}

fn f16_to_f32(h: u16) -> f32 {
    let sign = if h & 0x8000 != 0 { -1.0f32 } else { 1.0 };
    let exp = (h >> 10) & 0x1f;
    let frac = f32::from(h & 0x3ff);
    match exp {
        0 => sign * frac * 2f32.powi(-24),
        0x1f if frac == 0.0 => sign * f32::INFINITY,
        0x1f => f32::NAN,
        e => sign * (1.0 + frac / 1024.0) * 2f32.powi(i32::from(e) - 15),
    }
}

impl NdArray<'_> {
    /// Number of elements.
    pub fn len(&self) -> usize {
        self.shape.iter().product()
    }

    /// Whether it has no elements.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The shape as numpy prints it, e.g. `(224, 224, 3)`.
    pub fn shape_str(&self) -> String {
        shape_str(&self.shape)
    }

    /// Element `i` as `f64` (any dtype).
    pub fn get_f64(&self, i: usize) -> f64 {
        let n = self.dtype.size();
        let raw = &self.data[i * n..(i + 1) * n];
        let mut buf = [0u8; 8];
        buf[..n].copy_from_slice(raw);
        if self.big_endian {
            buf[..n].reverse();
        }
        match self.dtype {
            Dtype::Bool => f64::from(u8::from(buf[0] != 0)),
            Dtype::U8 => f64::from(buf[0]),
            Dtype::I8 => f64::from(buf[0] as i8),
            Dtype::U16 => f64::from(u16::from_le_bytes([buf[0], buf[1]])),
            Dtype::I16 => f64::from(i16::from_le_bytes([buf[0], buf[1]])),
            Dtype::U32 => f64::from(u32::from_le_bytes([buf[0], buf[1], buf[2], buf[3]])),
            Dtype::I32 => f64::from(i32::from_le_bytes([buf[0], buf[1], buf[2], buf[3]])),
            Dtype::U64 => u64::from_le_bytes(buf) as f64,
            Dtype::I64 => i64::from_le_bytes(buf) as f64,
            Dtype::F16 => f64::from(f16_to_f32(u16::from_le_bytes([buf[0], buf[1]]))),
            Dtype::F32 => f64::from(f32::from_le_bytes([buf[0], buf[1], buf[2], buf[3]])),
            Dtype::F64 => f64::from_le_bytes(buf),
        }
    }

    /// All elements as `f32`, in C order.
    pub fn to_f32(&self) -> Vec<f32> {
        if self.dtype == Dtype::F32 && !self.big_endian {
            return self
                .data
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect();
        }
        (0..self.len()).map(|i| self.get_f64(i) as f32).collect()
    }
}

/// `(a, b, c)` as numpy prints a shape.
pub fn shape_str(shape: &[usize]) -> String {
    match shape {
        [one] => format!("({one},)"),
        _ => {
            let parts: Vec<String> = shape.iter().map(|d| d.to_string()).collect();
            format!("({})", parts.join(", "))
        }
    }
}

/// The text of a bin or str key.
pub fn key_str<'a>(k: &ValueRef<'a>) -> Option<&'a str> {
    match k {
        ValueRef::String(s) => s.into_str(),
        ValueRef::Binary(b) => std::str::from_utf8(b).ok(),
        _ => None,
    }
}

/// The value under `key` of a map (bin or str keys).
pub fn map_get<'v, 'a>(
    map: &'v [(ValueRef<'a>, ValueRef<'a>)],
    key: &str,
) -> Option<&'v ValueRef<'a>> {
    map.iter().find(|(k, _)| key_str(k) == Some(key)).map(|(_, v)| v)
}

/// Whether `v` is an encoded numpy array or scalar.
pub fn is_numpy(v: &ValueRef<'_>) -> bool {
    match v {
        ValueRef::Map(m) => {
            map_get(m, "__ndarray__").is_some() || map_get(m, "__npgeneric__").is_some()
        }
        _ => false,
    }
}

fn as_usize(v: &ValueRef<'_>) -> Option<usize> {
    match v {
        ValueRef::Integer(i) => i.as_u64().and_then(|u| usize::try_from(u).ok()),
        _ => None,
    }
}

/// Decodes an array value of `field`: an encoded numpy array, a numpy scalar (shape `()`), or
/// a plain list of numbers (float64, 1-D).
pub fn decode_array<'a>(field: &str, v: &ValueRef<'a>) -> Result<ArrayValue<'a>, CodecError> {
    match v {
        ValueRef::Map(m) if map_get(m, "__ndarray__").is_some() => {
            let dtype_s = match map_get(m, "dtype") {
                Some(d) => {
                    key_str(d).ok_or_else(|| err(field, "numpy array `dtype` must be a string"))?
                }
                None => return Err(err(field, "numpy array without `dtype`")),
            };
            let (dtype, big_endian) = Dtype::parse(dtype_s).ok_or_else(|| {
                err(field, format!("unsupported dtype {dtype_s:?} (bool, integers, float16/32/64)"))
            })?;
            let shape = match map_get(m, "shape") {
                Some(ValueRef::Array(dims)) => {
                    dims.iter().map(as_usize).collect::<Option<Vec<_>>>().ok_or_else(|| {
                        err(field, "numpy array `shape` must hold non-negative integers")
                    })?
                }
                _ => return Err(err(field, "numpy array without a `shape` list")),
            };
            let data = match map_get(m, "data") {
                Some(ValueRef::Binary(b)) => *b,
                _ => return Err(err(field, "numpy array without binary `data`")),
            };
            let expected = shape
                .iter()
                .try_fold(dtype.size(), |acc, &d| acc.checked_mul(d))
                .ok_or_else(|| err(field, format!("shape {} overflows", shape_str(&shape))))?;
            if data.len() != expected {
                return Err(err(
                    field,
                    format!(
                        "{} array of shape {} needs {expected} bytes of data, got {}",
                        dtype.name(),
                        shape_str(&shape),
                        data.len()
                    ),
                ));
            }
            Ok(ArrayValue::Borrowed(NdArray { dtype, big_endian, shape, data }))
        }
        ValueRef::Map(m) if map_get(m, "__npgeneric__").is_some() => {
            let x = map_get(m, "data")
                .and_then(number)
                .ok_or_else(|| err(field, "numpy scalar without a number"))?;
            Ok(ArrayValue::Owned { shape: Vec::new(), values: vec![x] })
        }
        ValueRef::Array(items) => {
            let values = items
                .iter()
                .map(number)
                .collect::<Option<Vec<_>>>()
                .ok_or_else(|| err(field, "a list must hold only numbers"))?;
            Ok(ArrayValue::Owned { shape: vec![values.len()], values })
        }
        other => number(other)
            .map(|x| ArrayValue::Owned { shape: Vec::new(), values: vec![x] })
            .ok_or_else(|| err(field, format!("expected a numpy array, got {}", kind(other)))),
    }
}

/// An array: borrowed numpy data, or numbers from a plain list / scalar.
#[derive(Debug, Clone, PartialEq)]
pub enum ArrayValue<'a> {
    /// A numpy array.
    Borrowed(NdArray<'a>),
    /// A list of numbers or a scalar (float64).
    Owned {
        /// Dimensions (`[]` for a scalar).
        shape: Vec<usize>,
        /// Values.
        values: Vec<f64>,
    },
}

impl ArrayValue<'_> {
    /// Dimensions.
    pub fn shape(&self) -> &[usize] {
        match self {
            Self::Borrowed(a) => &a.shape,
            Self::Owned { shape, .. } => shape,
        }
    }

    /// Number of elements.
    pub fn len(&self) -> usize {
        match self {
            Self::Borrowed(a) => a.len(),
            Self::Owned { values, .. } => values.len(),
        }
    }

    /// Whether it has no elements.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// All elements as `f32`.
    pub fn to_f32(&self) -> Vec<f32> {
        match self {
            Self::Borrowed(a) => a.to_f32(),
            Self::Owned { values, .. } => values.iter().map(|&x| x as f32).collect(),
        }
    }
}

fn number(v: &ValueRef<'_>) -> Option<f64> {
    match v {
        ValueRef::Integer(i) => i.as_f64(),
        ValueRef::F32(x) => Some(f64::from(*x)),
        ValueRef::F64(x) => Some(*x),
        ValueRef::Boolean(b) => Some(f64::from(u8::from(*b))),
        _ => None,
    }
}

/// A short name of a value's kind, for error messages.
pub fn kind(v: &ValueRef<'_>) -> &'static str {
    match v {
        ValueRef::Nil => "None",
        ValueRef::Boolean(_) => "a bool",
        ValueRef::Integer(_) => "an integer",
        ValueRef::F32(_) | ValueRef::F64(_) => "a float",
        ValueRef::String(_) => "a string",
        ValueRef::Binary(_) => "bytes",
        ValueRef::Array(_) => "a list",
        ValueRef::Map(m) if is_numpy(v) && map_get(m, "__npgeneric__").is_some() => {
            "a numpy scalar"
        }
        ValueRef::Map(m) if map_get(m, "__ndarray__").is_some() => "a numpy array",
        ValueRef::Map(_) => "a dict",
        ValueRef::Ext(..) => "a msgpack extension",
    }
}

/// Most msgpack values (containers, keys and scalars together) one message may hold. An
/// openpi observation is a dict of a few numpy arrays (4 values each) and short lists; the
/// cap keeps a message of tiny values (a 4 MiB list of nils is 4M values, ~260 MiB decoded)
/// from costing more than ~2 MiB of decoded values.
pub const MAX_VALUES: usize = 1 << 16;

/// Deepest nesting of containers accepted.
pub const MAX_DEPTH: usize = 32;

/// Walks the msgpack bytes without decoding or allocating them per value: one value, at
/// most `max_values` values, at most [`MAX_DEPTH`] levels, every declared length within the
/// bytes left. Returns the first marker byte.
fn scan(message: &[u8], max_values: usize) -> Result<u8, CodecError> {
    let bad = |m: String| err("message", m);
    let first = *message.first().ok_or_else(|| bad("empty message".into()))?;
    let mut at = 0usize;
    // Values still expected in each open container (the outermost: the one message value).
    let mut open: Vec<u64> = vec![1];
    let mut seen = 0usize;
    let need = |at: usize, n: u64| -> Result<usize, CodecError> {
        usize::try_from(n)
            .ok()
            .and_then(|n| at.checked_add(n))
            .filter(|&end| end <= message.len())
            .ok_or_else(|| {
                bad(format!("not valid msgpack: a length at byte {at} runs past the end"))
            })
    };
    let be = |bytes: &[u8]| bytes.iter().fold(0u64, |v, &b| (v << 8) | u64::from(b));
    while let Some(left) = open.last_mut() {
        if *left == 0 {
            open.pop();
            continue;
        }
        *left -= 1;
        seen += 1;
        if seen > max_values {
            return Err(bad(format!("more than {max_values} msgpack values in one message")));
        }
        let marker = *message.get(at).ok_or_else(|| bad("not valid msgpack: truncated".into()))?;
        at += 1;
        // (payload bytes to skip, length-field bytes, items of a container)
        let (skip, len_bytes, items): (u64, usize, u64) = match marker {
            0x00..=0x7f | 0xe0..=0xff | 0xc0 | 0xc2 | 0xc3 => (0, 0, 0),
            0x80..=0x8f => (0, 0, 2 * u64::from(marker & 0x0f)),
            0x90..=0x9f => (0, 0, u64::from(marker & 0x0f)),
            0xa0..=0xbf => (u64::from(marker & 0x1f), 0, 0),
            0xc4 | 0xd9 => (0, 1, 0),
            0xc5 | 0xda => (0, 2, 0),
            0xc6 | 0xdb => (0, 4, 0),
            0xc7 => (1, 1, 0),
            0xc8 => (1, 2, 0),
            0xc9 => (1, 4, 0),
            0xca | 0xce | 0xd2 => (4, 0, 0),
            0xcb | 0xcf | 0xd3 => (8, 0, 0),
            0xcc | 0xd0 => (1, 0, 0),
            0xcd | 0xd1 => (2, 0, 0),
            0xd4 => (2, 0, 0),
            0xd5 => (3, 0, 0),
            0xd6 => (5, 0, 0),
            0xd7 => (9, 0, 0),
            0xd8 => (17, 0, 0),
            0xdc => (0, 2, u64::MAX),
            0xdd => (0, 4, u64::MAX),
            0xde => (0, 2, u64::MAX - 1),
            0xdf => (0, 4, u64::MAX - 1),
            0xc1 => {
                return Err(bad(format!("not valid msgpack: reserved byte 0xc1 at {}", at - 1)));
            }
        };
        let (skip, items) = if len_bytes > 0 {
            let end = need(at, len_bytes as u64)?;
            let n = be(&message[at..end]);
            at = end;
            match items {
                u64::MAX => (0, n),
                m if m == u64::MAX - 1 => (0, 2 * n),
                _ => (skip + n, 0),
            }
        } else {
            (skip, items)
        };
        at = need(at, skip)?;
        if items > 0 {
            // Every item takes at least one byte.
            need(at, items)?;
            if open.len() >= MAX_DEPTH {
                return Err(bad(format!("nesting deeper than {MAX_DEPTH} levels")));
            }
            open.push(items);
        }
    }
    if at != message.len() {
        return Err(bad(format!("{} trailing bytes after the msgpack value", message.len() - at)));
    }
    Ok(first)
}

/// Decodes one msgpack message (the whole frame must be one value, of at most
/// [`MAX_VALUES`] values); its size is checked before anything is allocated for it.
pub fn decode(message: &[u8]) -> Result<ValueRef<'_>, CodecError> {
    scan(message, MAX_VALUES)?;
    let mut rd = message;
    let v = rmpv::decode::read_value_ref(&mut rd)
        .map_err(|e| err("message", format!("not valid msgpack: {e}")))?;
    if !rd.is_empty() {
        return Err(err("message", format!("{} trailing bytes after the msgpack value", rd.len())));
    }
    Ok(v)
}

/// [`decode`] for an observation: the message must be a dict, which is checked on its first
/// byte, before anything else.
pub fn decode_observation(message: &[u8]) -> Result<ValueRef<'_>, CodecError> {
    match message.first() {
        Some(0x80..=0x8f | 0xde | 0xdf) => decode(message),
        Some(_) => Err(err("message", "the observation must be a dict (a msgpack map)")),
        None => Err(err("message", "empty message")),
    }
}

/// An encoded numpy array of `float32` values with `shape`, as openpi's client decodes it.
pub fn f32_array(shape: &[usize], values: &[f32]) -> Value {
    let mut data = Vec::with_capacity(values.len() * 4);
    for v in values {
        data.extend_from_slice(&v.to_le_bytes());
    }
    Value::Map(vec![
        (Value::Binary(b"__ndarray__".to_vec()), Value::Boolean(true)),
        (Value::Binary(b"data".to_vec()), Value::Binary(data)),
        (Value::Binary(b"dtype".to_vec()), Value::from("<f4")),
        (
            Value::Binary(b"shape".to_vec()),
            Value::Array(shape.iter().map(|&d| Value::from(d as u64)).collect()),
        ),
    ])
}

/// A map with string keys.
pub fn str_map(entries: Vec<(&str, Value)>) -> Value {
    Value::Map(entries.into_iter().map(|(k, v)| (Value::from(k), v)).collect())
}

/// Encodes `v` as one msgpack message.
pub fn encode(v: &Value) -> Vec<u8> {
    let mut out = Vec::new();
    // Writing to a Vec cannot fail.
    let _ = rmpv::encode::write_value(&mut out, v);
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Bytes as Python's `openpi_client.msgpack_numpy.packb({"x": np.arange(6, dtype=np.uint8)
    /// .reshape(2, 3), "s": np.float32(1.5), "prompt": "hi"})` writes them (msgpack 1.x,
    /// `use_bin_type=True`): checked byte for byte against the real package.
    const PACKED: &[u8] = &[
        0x83, 0xa1, b'x', 0x84, 0xc4, 0x0b, b'_', b'_', b'n', b'd', b'a', b'r', b'r', b'a', b'y',
        b'_', b'_', 0xc3, 0xc4, 0x04, b'd', b'a', b't', b'a', 0xc4, 0x06, 0, 1, 2, 3, 4, 5, 0xc4,
        0x05, b'd', b't', b'y', b'p', b'e', 0xa3, b'|', b'u', b'1', 0xc4, 0x05, b's', b'h', b'a',
        b'p', b'e', 0x92, 0x02, 0x03, 0xa1, b's', 0x83, 0xc4, 0x0d, b'_', b'_', b'n', b'p', b'g',
        b'e', b'n', b'e', b'r', b'i', b'c', b'_', b'_', 0xc3, 0xc4, 0x04, b'd', b'a', b't', b'a',
        0xcb, 0x3f, 0xf8, 0, 0, 0, 0, 0, 0, 0xc4, 0x05, b'd', b't', b'y', b'p', b'e', 0xa3, b'<',
        b'f', b'4', 0xa6, b'p', b'r', b'o', b'm', b'p', b't', 0xa2, b'h', b'i',
    ];

    #[test]
    fn decodes_what_openpi_client_packs() {
        let v = decode(PACKED).unwrap();
        let ValueRef::Map(m) = &v else { panic!("not a map") };
        let x = decode_array("x", map_get(m, "x").unwrap()).unwrap();
        let ArrayValue::Borrowed(a) = &x else { panic!("not borrowed") };
        assert_eq!(
            (a.dtype, a.shape.as_slice(), a.data),
            (Dtype::U8, &[2usize, 3][..], &[0u8, 1, 2, 3, 4, 5][..])
        );
        assert_eq!(x.to_f32(), vec![0.0, 1.0, 2.0, 3.0, 4.0, 5.0]);
        let s = decode_array("s", map_get(m, "s").unwrap()).unwrap();
        assert_eq!((s.shape(), s.to_f32()), (&[][..], vec![1.5]));
        assert_eq!(key_str(map_get(m, "prompt").unwrap()), Some("hi"));
    }

    #[test]
    fn dtypes_and_endianness() {
        let le = 1.25f32.to_le_bytes();
        let a = NdArray { dtype: Dtype::F32, big_endian: false, shape: vec![1], data: &le };
        assert_eq!(a.to_f32(), vec![1.25]);
        let be = 1.25f64.to_be_bytes();
        let b = NdArray { dtype: Dtype::F64, big_endian: true, shape: vec![1], data: &be };
        assert_eq!(b.to_f32(), vec![1.25]);
        let h = 0x3e00u16.to_le_bytes(); // float16 1.5
        let c = NdArray { dtype: Dtype::F16, big_endian: false, shape: vec![1], data: &h };
        assert_eq!(c.to_f32(), vec![1.5]);
        let i = (-3i16).to_le_bytes();
        let d = NdArray { dtype: Dtype::I16, big_endian: false, shape: vec![1], data: &i };
        assert_eq!(d.to_f32(), vec![-3.0]);
        assert_eq!(Dtype::parse("|u1"), Some((Dtype::U8, false)));
        assert_eq!(Dtype::parse(">i8"), Some((Dtype::I64, true)));
        assert_eq!(Dtype::parse("<c8"), None);
        assert_eq!(Dtype::parse("|O"), None);
    }

    #[test]
    fn malformed_arrays_name_the_field() {
        let bad = |entries: Vec<(&[u8], Value)>| {
            let v = Value::Map(
                entries.into_iter().map(|(k, v)| (Value::Binary(k.to_vec()), v)).collect(),
            );
            let bytes = encode(&v);
            let r = decode(&bytes).unwrap();
            decode_array("observation/state", &r).unwrap_err()
        };
        let shape = Value::Array(vec![Value::from(2)]);
        let e = bad(vec![
            (b"__ndarray__", Value::Boolean(true)),
            (b"data", Value::Binary(vec![0; 4])),
            (b"dtype", Value::from("<f4")),
            (b"shape", shape.clone()),
        ]);
        assert_eq!(e.field, "observation/state");
        assert!(e.message.contains("needs 8 bytes of data, got 4"), "{e}");
        let e = bad(vec![
            (b"__ndarray__", Value::Boolean(true)),
            (b"data", Value::Binary(vec![0; 16])),
            (b"dtype", Value::from("<c8")),
            (b"shape", shape),
        ]);
        assert!(e.message.contains("unsupported dtype \"<c8\""), "{e}");
        let e = bad(vec![(b"__ndarray__", Value::Boolean(true))]);
        assert!(e.message.contains("dtype"), "{e}");
        let s = encode(&Value::from("text"));
        let e = decode_array("k", &decode(&s).unwrap()).unwrap_err();
        assert_eq!(e.to_string(), "k: expected a numpy array, got a string");
        assert!(decode(&[0x92, 0x01]).unwrap_err().message.contains("not valid msgpack"));
        assert!(decode(&[0x01, 0x02]).unwrap_err().message.contains("trailing"));
    }

    #[test]
    fn encodes_float32_arrays_like_numpy() {
        let v = f32_array(&[2, 2], &[1.0, 2.0, 3.0, -4.5]);
        let bytes = encode(&v);
        let r = decode(&bytes).unwrap();
        let a = decode_array("actions", &r).unwrap();
        assert_eq!(a.shape(), &[2, 2]);
        assert_eq!(a.to_f32(), vec![1.0, 2.0, 3.0, -4.5]);
        // The keys are bin (Python bytes), as `unpack_array` looks them up.
        let ValueRef::Map(m) = r else { panic!() };
        assert!(m.iter().all(|(k, _)| matches!(k, ValueRef::Binary(_))));
        assert_eq!(shape_str(&[3]), "(3,)");
        assert_eq!(shape_str(&[224, 224, 3]), "(224, 224, 3)");
    }

    #[test]
    fn sizes_are_checked_before_decoding() {
        // A 4 MiB list of nils: refused by the value count, without decoding it.
        let mut nils = vec![0xdd];
        nils.extend_from_slice(&(4u32 << 20).to_be_bytes());
        nils.resize(nils.len() + (4 << 20), 0xc0);
        let e = decode(&nils).unwrap_err();
        assert!(e.message.contains("more than 65536 msgpack values"), "{e}");
        assert!(decode_observation(&nils).unwrap_err().message.contains("must be a dict"));
        // A declared length past the end.
        assert!(
            decode(&[0xdd, 0xff, 0xff, 0xff, 0xff, 0xc0]).unwrap_err().message.contains("past")
        );
        assert!(decode(&[0xc6, 0xff, 0xff, 0xff, 0xff]).unwrap_err().message.contains("past"));
        // Deep nesting.
        let deep = vec![0x91; 100];
        assert!(decode(&deep).unwrap_err().message.contains("nesting"));
        // Every marker kind is walked like rmpv reads it.
        let v = str_map(vec![
            ("a", f32_array(&[2], &[1.0, 2.0])),
            ("b", Value::from(-3i64)),
            ("c", Value::from(1u64 << 40)),
            ("d", Value::F64(0.5)),
            ("e", Value::Ext(3, vec![1, 2, 3, 4, 5, 6, 7])),
            ("f", Value::Array(vec![Value::Nil; 20])),
        ]);
        let mut bytes = Vec::new();
        rmpv::encode::write_value(&mut bytes, &v).unwrap();
        assert!(decode_observation(&bytes).is_ok());
    }
}
