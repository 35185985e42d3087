//! Element types of safetensors files and their conversion to f32 / f16.

use half::{bf16, f16};

/// A safetensors element type. Only `F16`, `BF16` and `F32` are accepted for
/// weights; the integer types appear in input files (token ids, flags).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum DType {
    F16,
    BF16,
    F32,
    F64,
    I32,
    I64,
    U8,
    I8,
    Bool,
    I16,
    U16,
    U32,
    U64,
}

impl DType {
    /// Parses the dtype string of a safetensors header.
    pub fn parse(s: &str) -> Option<DType> {
        Some(match s {
            "F16" => DType::F16,
            "BF16" => DType::BF16,
            "F32" => DType::F32,
            "F64" => DType::F64,
            "I32" => DType::I32,
            "I64" => DType::I64,
            "U8" => DType::U8,
            "I8" => DType::I8,
            "BOOL" => DType::Bool,
            "I16" => DType::I16,
            "U16" => DType::U16,
            "U32" => DType::U32,
            "U64" => DType::U64,
            _ => return None,
        })
    }

    /// The header spelling.
    pub fn as_str(self) -> &'static str {
        match self {
            DType::F16 => "F16",
            DType::BF16 => "BF16",
            DType::F32 => "F32",
            DType::F64 => "F64",
            DType::I32 => "I32",
            DType::I64 => "I64",
            DType::U8 => "U8",
            DType::I8 => "I8",
            DType::Bool => "BOOL",
            DType::I16 => "I16",
            DType::U16 => "U16",
            DType::U32 => "U32",
            DType::U64 => "U64",
        }
    }

    /// Bytes per element.
    pub fn size(self) -> usize {
        match self {
            DType::U8 | DType::I8 | DType::Bool => 1,
            DType::F16 | DType::BF16 | DType::I16 | DType::U16 => 2,
            DType::F32 | DType::I32 | DType::U32 => 4,
            DType::F64 | DType::I64 | DType::U64 => 8,
        }
    }

    /// Whether weights may be stored in this type.
    pub fn is_float_weight(self) -> bool {
        matches!(self, DType::F16 | DType::BF16 | DType::F32)
    }
}

impl std::fmt::Display for DType {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// Converts little-endian float bytes of `dtype` to f32. Works on unaligned
/// bytes (a memory map gives no alignment guarantee for a tensor's offset).
pub fn floats_to_f32(dtype: DType, bytes: &[u8]) -> Option<Vec<f32>> {
    Some(match dtype {
        DType::F32 => bytes
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect(),
        DType::F16 => bytes
            .chunks_exact(2)
            .map(|c| f16::from_le_bytes([c[0], c[1]]).to_f32())
            .collect(),
        DType::BF16 => bytes
            .chunks_exact(2)
            .map(|c| bf16::from_le_bytes([c[0], c[1]]).to_f32())
            .collect(),
        DType::F64 => bytes
            .chunks_exact(8)
            .map(|c| f64::from_le_bytes(c.try_into().unwrap()) as f32)
            .collect(),
        _ => return None,
    })
}

/// Non-finite values (NaN, infinity) among little-endian float bytes of `dtype`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NonFinite {
    /// How many values are NaN or infinite.
    pub count: usize,
    /// The first of them: its index and value.
    pub first: (usize, f64),
}

/// Scans float bytes of `dtype` for NaN and infinity without converting or
/// allocating (a 500 MB embedding is read in place). `None` when every value
/// is finite or `dtype` is not a float type.
pub fn non_finite(dtype: DType, bytes: &[u8]) -> Option<NonFinite> {
    fn scan(values: impl Iterator<Item = f64>) -> Option<NonFinite> {
        let mut found: Option<NonFinite> = None;
        for (i, v) in values.enumerate() {
            if !v.is_finite() {
                match &mut found {
                    Some(f) => f.count += 1,
                    None => {
                        found = Some(NonFinite {
                            count: 1,
                            first: (i, v),
                        })
                    }
                }
            }
        }
        found
    }
    match dtype {
        DType::F32 => scan(
            bytes
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]) as f64),
        ),
        DType::F16 => scan(
            bytes
                .chunks_exact(2)
                .map(|c| f16::from_le_bytes([c[0], c[1]]).to_f64()),
        ),
        DType::BF16 => scan(
            bytes
                .chunks_exact(2)
                .map(|c| bf16::from_le_bytes([c[0], c[1]]).to_f64()),
        ),
        DType::F64 => scan(
            bytes
                .chunks_exact(8)
                .map(|c| f64::from_le_bytes(c.try_into().unwrap())),
        ),
        _ => None,
    }
}

/// Converts little-endian float bytes of `dtype` to f16 (round to nearest).
pub fn floats_to_f16(dtype: DType, bytes: &[u8]) -> Option<Vec<f16>> {
    Some(match dtype {
        DType::F16 => bytes
            .chunks_exact(2)
            .map(|c| f16::from_le_bytes([c[0], c[1]]))
            .collect(),
        _ => floats_to_f32(dtype, bytes)?
            .into_iter()
            .map(f16::from_f32)
            .collect(),
    })
}

/// Converts little-endian integer bytes to i64 (token ids, indices, flags).
pub fn ints_to_i64(dtype: DType, bytes: &[u8]) -> Option<Vec<i64>> {
    Some(match dtype {
        DType::I32 => bytes
            .chunks_exact(4)
            .map(|c| i32::from_le_bytes([c[0], c[1], c[2], c[3]]) as i64)
            .collect(),
        DType::I64 => bytes
            .chunks_exact(8)
            .map(|c| i64::from_le_bytes(c.try_into().unwrap()))
            .collect(),
        DType::U32 => bytes
            .chunks_exact(4)
            .map(|c| u32::from_le_bytes([c[0], c[1], c[2], c[3]]) as i64)
            .collect(),
        DType::I16 => bytes
            .chunks_exact(2)
            .map(|c| i16::from_le_bytes([c[0], c[1]]) as i64)
            .collect(),
        DType::U16 => bytes
            .chunks_exact(2)
            .map(|c| u16::from_le_bytes([c[0], c[1]]) as i64)
            .collect(),
        DType::U8 | DType::Bool => bytes.iter().map(|&b| b as i64).collect(),
        DType::I8 => bytes.iter().map(|&b| b as i8 as i64).collect(),
        _ => return None,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn conversions_round_trip() {
        let vals = [1.5f32, -2.25, 0.0, 65504.0];
        let f32_bytes: Vec<u8> = vals.iter().flat_map(|v| v.to_le_bytes()).collect();
        assert_eq!(floats_to_f32(DType::F32, &f32_bytes).unwrap(), vals);
        let f16_bytes: Vec<u8> = vals
            .iter()
            .flat_map(|v| f16::from_f32(*v).to_le_bytes())
            .collect();
        assert_eq!(floats_to_f32(DType::F16, &f16_bytes).unwrap(), vals);
        let bf_bytes: Vec<u8> = [1.5f32, -2.25]
            .iter()
            .flat_map(|v| bf16::from_f32(*v).to_le_bytes())
            .collect();
        assert_eq!(floats_to_f32(DType::BF16, &bf_bytes).unwrap(), [1.5, -2.25]);
        assert!(floats_to_f32(DType::I32, &f32_bytes).is_none());
        let ints: Vec<u8> = [7i32, -3].iter().flat_map(|v| v.to_le_bytes()).collect();
        assert_eq!(ints_to_i64(DType::I32, &ints).unwrap(), [7, -3]);
    }

    #[test]
    fn non_finite_values_are_found_in_every_float_type() {
        let vals = [1.0f32, f32::INFINITY, 0.0, f32::NAN, -f32::INFINITY];
        let f32_bytes: Vec<u8> = vals.iter().flat_map(|v| v.to_le_bytes()).collect();
        let f16_bytes: Vec<u8> = vals
            .iter()
            .flat_map(|v| f16::from_f32(*v).to_le_bytes())
            .collect();
        let bf_bytes: Vec<u8> = vals
            .iter()
            .flat_map(|v| bf16::from_f32(*v).to_le_bytes())
            .collect();
        let f64_bytes: Vec<u8> = vals
            .iter()
            .flat_map(|v| (*v as f64).to_le_bytes())
            .collect();
        for (dtype, bytes) in [
            (DType::F32, f32_bytes),
            (DType::F16, f16_bytes),
            (DType::BF16, bf_bytes),
            (DType::F64, f64_bytes),
        ] {
            let nf = non_finite(dtype, &bytes).unwrap();
            assert_eq!((nf.count, nf.first), (3, (1, f64::INFINITY)), "{dtype}");
            assert_eq!(non_finite(dtype, &bytes[..dtype.size()]), None, "{dtype}");
        }
        // 65504 is the largest finite f16; integers are never non-finite.
        assert_eq!(non_finite(DType::F16, &f16::MAX.to_le_bytes()), None);
        assert_eq!(non_finite(DType::I32, &[0xff; 8]), None);
    }
}
