//! `.npy` files (numpy format 1.0) holding little-endian f32 arrays in C order.

use std::path::Path;

use anyhow::{bail, Context, Result};

const MAGIC: &[u8] = b"\x93NUMPY";

/// An n-dimensional f32 array in C (row-major) order.
#[derive(Clone, Debug, PartialEq)]
pub struct Array {
    pub shape: Vec<usize>,
    pub data: Vec<f32>,
}

impl Array {
    pub fn new(shape: Vec<usize>, data: Vec<f32>) -> Result<Self> {
        let n: usize = shape.iter().product();
        if n != data.len() {
            bail!("array of shape {shape:?} needs {n} values, got {}", data.len());
        }
        Ok(Self { shape, data })
    }
}

/// Serialises an array as `.npy` bytes.
pub fn to_bytes(a: &Array) -> Vec<u8> {
    let shape = match a.shape.len() {
        1 => format!("({},)", a.shape[0]),
        _ => format!("({})", a.shape.iter().map(|d| d.to_string()).collect::<Vec<_>>().join(", ")),
    };
    let mut header = format!("{{'descr': '<f4', 'fortran_order': False, 'shape': {shape}, }}");
    // Pad so that the data starts on a 64-byte boundary, as numpy itself does.
    let unpadded = MAGIC.len() + 2 + 2 + header.len() + 1;
    header.push_str(&" ".repeat((64 - unpadded % 64) % 64));
    header.push('\n');
    let mut out = Vec::with_capacity(MAGIC.len() + 4 + header.len() + 4 * a.data.len());
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(&[1, 0]);
    out.extend_from_slice(&(header.len() as u16).to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    for v in &a.data {
        out.extend_from_slice(&v.to_le_bytes());
    }
    out
}

pub fn write(path: &Path, a: &Array) -> Result<()> {
    std::fs::write(path, to_bytes(a)).with_context(|| format!("cannot write {}", path.display()))
}

/// Value of `key` in numpy's header dict (a Python literal), as raw text.
fn header_field<'a>(header: &'a str, key: &str) -> Option<&'a str> {
    let pat = format!("'{key}':");
    let start = header.find(&pat)? + pat.len();
    let rest = header[start..].trim_start();
    let end = if rest.starts_with('(') {
        rest.find(')')? + 1
    } else {
        rest.find([',', '}'])?
    };
    Some(rest[..end].trim())
}

/// Parses `.npy` bytes; `name` is used in error messages.
pub fn from_bytes(bytes: &[u8], name: &str) -> Result<Array> {
    if bytes.len() < 10 || &bytes[..6] != MAGIC {
        bail!("{name}: not a .npy file (bad magic)");
    }
    let (major, header_start, header_len) = match bytes[6] {
        1 => (1, 10, u16::from_le_bytes([bytes[8], bytes[9]]) as usize),
        2 | 3 if bytes.len() >= 12 => {
            (bytes[6], 12, u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize)
        }
        v => bail!("{name}: unsupported .npy format version {v}"),
    };
    let data_start = header_start + header_len;
    if bytes.len() < data_start {
        bail!("{name}: truncated header (format {major})");
    }
    let header = std::str::from_utf8(&bytes[header_start..data_start])
        .with_context(|| format!("{name}: header is not text"))?;
    let descr = header_field(header, "descr")
        .with_context(|| format!("{name}: header has no 'descr'"))?
        .trim_matches(|c| c == '\'' || c == '"');
    if descr != "<f4" {
        bail!("{name}: dtype is '{descr}', expected '<f4' (little-endian float32)");
    }
    match header_field(header, "fortran_order") {
        Some("False") => {}
        Some("True") => bail!("{name}: array is in Fortran order, expected C order"),
        _ => bail!("{name}: header has no valid 'fortran_order'"),
    }
    let shape_text =
        header_field(header, "shape").with_context(|| format!("{name}: header has no 'shape'"))?;
    let shape = shape_text
        .trim_matches(|c| c == '(' || c == ')')
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|s| s.parse::<usize>())
        .collect::<Result<Vec<_>, _>>()
        .with_context(|| format!("{name}: cannot parse shape {shape_text}"))?;
    let payload = &bytes[data_start..];
    let needed = shape.iter().try_fold(4usize, |n, &d| n.checked_mul(d));
    if needed != Some(payload.len()) {
        let needed = needed.map_or("more than 2^64".to_string(), |n| n.to_string());
        bail!("{name}: shape {shape:?} needs {needed} data bytes, file has {}", payload.len());
    }
    let data = payload.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
    Ok(Array { shape, data })
}

pub fn read(path: &Path) -> Result<Array> {
    let bytes = std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
    from_bytes(&bytes, &path.display().to_string())
}

/// Reads an array and checks its shape; `None` in `expected` accepts any size on that axis.
pub fn read_shaped(path: &Path, expected: &[Option<usize>]) -> Result<Array> {
    let a = read(path)?;
    let fits = a.shape.len() == expected.len()
        && a.shape.iter().zip(expected).all(|(d, e)| e.is_none_or(|e| e == *d));
    if !fits {
        let want: Vec<String> =
            expected.iter().map(|e| e.map_or("N".to_string(), |v| v.to_string())).collect();
        bail!("{}: shape is {:?}, expected [{}]", path.display(), a.shape, want.join(", "));
    }
    Ok(a)
}
