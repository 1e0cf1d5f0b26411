//! Just enough of NumPy's `.npy` format (version 1.0, C order, little-endian) to write our shards
//! and to read them back strictly: any header or length that does not fit is an error.

use anyhow::{Result, bail};

#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Dtype {
    U8,
    U32,
    F32,
}

impl Dtype {
    pub fn size(self) -> usize {
        match self {
            Dtype::U8 => 1,
            Dtype::U32 | Dtype::F32 => 4,
        }
    }

    fn descr(self) -> &'static str {
        match self {
            Dtype::U8 => "|u1",
            Dtype::U32 => "<u4",
            Dtype::F32 => "<f4",
        }
    }

    fn from_descr(d: &str) -> Option<Self> {
        match d {
            "|u1" | "<u1" => Some(Dtype::U8),
            "<u4" => Some(Dtype::U32),
            "<f4" => Some(Dtype::F32),
            _ => None,
        }
    }
}

const MAGIC: &[u8] = b"\x93NUMPY";

/// The header of an `.npy` file holding an array of `dtype` and `shape`.
pub fn header(dtype: Dtype, shape: &[usize]) -> Vec<u8> {
    let dims: Vec<String> = shape.iter().map(|d| d.to_string()).collect();
    let shape = if dims.len() == 1 {
        format!("({},)", dims[0])
    } else {
        format!("({})", dims.join(", "))
    };
    let mut dict = format!(
        "{{'descr': '{}', 'fortran_order': False, 'shape': {shape}, }}",
        dtype.descr()
    );
    // Magic (6) + version (2) + length (2) + dict + newline, padded to a multiple of 64.
    let unpadded = 10 + dict.len() + 1;
    dict.push_str(&" ".repeat(unpadded.next_multiple_of(64) - unpadded));
    dict.push('\n');
    let mut out = MAGIC.to_vec();
    out.extend_from_slice(&[1, 0]);
    out.extend_from_slice(&(dict.len() as u16).to_le_bytes());
    out.extend_from_slice(dict.as_bytes());
    out
}

/// Parses a header: dtype, shape and the offset of the data.
pub fn parse_header(bytes: &[u8]) -> Result<(Dtype, Vec<usize>, usize)> {
    if bytes.len() < 10 || &bytes[..6] != MAGIC {
        bail!("not an .npy file (bad magic)");
    }
    let (len, start) = match bytes[6] {
        1 => (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10),
        2 | 3 if bytes.len() >= 12 => (
            u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize,
            12,
        ),
        v => bail!(".npy version {v} is not supported"),
    };
    let Some(dict) = bytes.get(start..start + len) else {
        bail!("truncated .npy header");
    };
    let dict = std::str::from_utf8(dict).map_err(|_| anyhow::anyhow!(".npy header is not text"))?;
    let field = |key: &str| -> Result<&str> {
        let at = dict
            .find(&format!("'{key}':"))
            .ok_or_else(|| anyhow::anyhow!(".npy header has no '{key}'"))?;
        Ok(dict[at + key.len() + 3..].trim_start())
    };
    let descr = field("descr")?;
    let descr = descr
        .trim_start_matches('\'')
        .split('\'')
        .next()
        .unwrap_or("");
    let Some(dtype) = Dtype::from_descr(descr) else {
        bail!(".npy dtype {descr:?} is not one of u1, <u4, <f4");
    };
    if !field("fortran_order")?.starts_with("False") {
        bail!(".npy array is in Fortran order");
    }
    let shape = field("shape")?;
    let inner = shape
        .strip_prefix('(')
        .and_then(|s| s.split(')').next())
        .unwrap_or("");
    let mut dims = Vec::new();
    for d in inner.split(',').map(str::trim).filter(|d| !d.is_empty()) {
        dims.push(
            d.parse::<usize>()
                .map_err(|_| anyhow::anyhow!(".npy shape {inner:?} is not a tuple of sizes"))?,
        );
    }
    Ok((dtype, dims, start + len))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn header_round_trips_and_is_aligned() {
        for shape in [vec![7], vec![3, 128, 128, 3], vec![0, 2]] {
            let h = header(Dtype::F32, &shape);
            assert_eq!(h.len() % 64, 0);
            let (d, s, off) = parse_header(&h).unwrap();
            assert_eq!((d, s, off), (Dtype::F32, shape, h.len()));
        }
        assert!(parse_header(b"garbage...").is_err());
    }
}
