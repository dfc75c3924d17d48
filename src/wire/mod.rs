//! The wire format both ends share: the generated `cknet.v1` messages ([`pb`]) and the tensor codec
//! (f32, f16 and u8 tensors to and from plain `f32` vectors). The daemon (`serve`) and the client
//! (`client`) both build on it; neither depends on the other.

pub mod pb;

use bytes::Bytes;

/// A field of a message that does not hold what it must: the field's path and why.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{field}: {reason}")]
pub struct FieldError {
    pub field: String,
    pub reason: String,
}

impl FieldError {
    pub fn new(field: impl Into<String>, reason: impl Into<String>) -> Self {
        Self {
            field: field.into(),
            reason: reason.into(),
        }
    }
}

/// Largest tensor accepted, in elements (a 4 GiB message of u8 data).
const MAX_TENSOR_ELEMENTS: usize = 1 << 32;

/// A validated f32 tensor.
#[derive(Debug, Clone)]
pub struct Dense {
    pub shape: Vec<usize>,
    pub values: Vec<f32>,
}

/// Reads a wire tensor as f32 (u8 data scaled to [0, 1]); checks shape, length and finiteness.
pub fn dense(t: &pb::Tensor, field: &str) -> Result<Dense, FieldError> {
    let shape: Vec<usize> = t.shape.iter().map(|&d| d as usize).collect();
    if shape.contains(&0) {
        return Err(FieldError::new(
            format!("{field}.shape"),
            format!("{shape:?} has a zero dimension"),
        ));
    }
    let count = shape.iter().try_fold(1usize, |acc, &d| acc.checked_mul(d));
    // No message can carry more elements than bytes; the cap also keeps `count * 4` from overflowing.
    let Some(count) = count.filter(|&c| !shape.is_empty() && c <= MAX_TENSOR_ELEMENTS) else {
        return Err(FieldError::new(
            format!("{field}.shape"),
            format!("{shape:?} is empty or too large"),
        ));
    };
    let dtype = pb::Dtype::try_from(t.dtype).map_err(|_| {
        FieldError::new(
            format!("{field}.dtype"),
            format!("unknown value {}", t.dtype),
        )
    })?;
    let values: Vec<f32> = if !t.data.is_empty() {
        let (width, name) = match dtype {
            pb::Dtype::U8 => (1, "u8"),
            pb::Dtype::F16 => (2, "f16"),
            pb::Dtype::Unspecified | pb::Dtype::F32 => (4, "f32"),
        };
        if t.data.len() != count * width {
            return Err(FieldError::new(
                format!("{field}.data"),
                format!(
                    "{} bytes, shape {shape:?} of {name} needs {}",
                    t.data.len(),
                    count * width
                ),
            ));
        }
        match dtype {
            pb::Dtype::U8 => t.data.iter().map(|&b| b as f32 / 255.0).collect(),
            pb::Dtype::F16 => t
                .data
                .chunks_exact(2)
                .map(|b| half::f16::from_le_bytes([b[0], b[1]]).to_f32())
                .collect(),
            pb::Dtype::Unspecified | pb::Dtype::F32 => t
                .data
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes(b.try_into().expect("4 bytes")))
                .collect(),
        }
    } else {
        if matches!(dtype, pb::Dtype::U8 | pb::Dtype::F16) {
            return Err(FieldError::new(
                format!("{field}.values"),
                "u8 and f16 tensors go in `data`",
            ));
        }
        if t.values.len() != count {
            return Err(FieldError::new(
                format!("{field}.values"),
                format!("{} values, shape {shape:?} needs {count}", t.values.len()),
            ));
        }
        t.values.clone()
    };
    if let Some(i) = values.iter().position(|v| !v.is_finite()) {
        return Err(FieldError::new(
            field,
            format!("element {i} is {}", values[i]),
        ));
    }
    Ok(Dense { shape, values })
}

/// An f32 wire tensor (packed `data`).
pub fn tensor(shape: &[usize], values: &[f32]) -> pb::Tensor {
    tensor_owned(shape, values.to_vec())
}

/// An f32 wire tensor whose bytes are the vector's own buffer: a large reply is not copied once
/// more than it must be.
pub fn tensor_owned(shape: &[usize], values: Vec<f32>) -> pb::Tensor {
    pb::Tensor {
        shape: shape.iter().map(|&d| d as u32).collect(),
        dtype: pb::Dtype::F32 as i32,
        data: le_bytes(values),
        values: vec![],
    }
}

/// A wire tensor of `dtype` (F32 or F16; validated by the caller).
pub fn tensor_as(dtype: pb::Dtype, shape: &[usize], values: Vec<f32>) -> pb::Tensor {
    if dtype != pb::Dtype::F16 {
        return tensor_owned(shape, values);
    }
    use half::slice::HalfFloatSliceExt;
    use half::vec::HalfFloatVecExt;
    // The slice conversion uses the CPU's F16C instructions where it has them.
    let mut halves = vec![half::f16::ZERO; values.len()];
    halves.convert_from_f32_slice(&values);
    pb::Tensor {
        shape: shape.iter().map(|&d| d as u32).collect(),
        dtype: pb::Dtype::F16 as i32,
        data: le_bytes::<u16>(halves.reinterpret_into()),
        values: vec![],
    }
}

/// The little-endian bytes of plain numbers: the vector's own buffer, lent without a copy.
fn le_bytes<T: bytemuck::Pod + Send + Sync>(values: Vec<T>) -> Bytes {
    struct Le<T>(Vec<T>);
    impl<T: bytemuck::Pod> AsRef<[u8]> for Le<T> {
        fn as_ref(&self) -> &[u8] {
            bytemuck::cast_slice(&self.0)
        }
    }
    Bytes::from_owner(Le(values))
}

// Wire tensors are little-endian and `le_bytes` lends memory as it is.
#[cfg(not(target_endian = "little"))]
compile_error!("cknet's wire format is little-endian; big-endian targets are not supported");

/// An f32 wire tensor from f64 values.
pub fn tensor_f64(shape: &[usize], values: &[f64]) -> pb::Tensor {
    let narrow: Vec<f32> = values.iter().map(|&v| v as f32).collect();
    tensor(shape, &narrow)
}

/// A goal on the wire: its target and linear term (its weights travel beside it, in the request's
/// `q` and `r`).
pub fn goal(g: &crate::goal::Goal) -> pb::Goal {
    pb::Goal {
        target: g.target.clone(),
        cost: String::new(),
        linear: g.linear.clone(),
    }
}

/// The wire's name of a planner.
pub fn plan_method(kind: crate::goal::PlannerKind) -> pb::PlanMethod {
    use crate::goal::PlannerKind;
    match kind {
        PlannerKind::Lqr => pb::PlanMethod::Lqr,
        PlannerKind::Cem => pb::PlanMethod::Cem,
        PlannerKind::Mpc => pb::PlanMethod::Mpc,
    }
}

/// The planner a wire method names; `None` for `UNSPECIFIED` (the task's own).
pub fn planner_kind(method: pb::PlanMethod) -> Option<crate::goal::PlannerKind> {
    use crate::goal::PlannerKind;
    match method {
        pb::PlanMethod::Lqr => Some(PlannerKind::Lqr),
        pb::PlanMethod::Cem => Some(PlannerKind::Cem),
        pb::PlanMethod::Mpc => Some(PlannerKind::Mpc),
        pb::PlanMethod::Unspecified => None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn f16_tensors_round_trip_and_their_length_is_checked() {
        let t = tensor_as(pb::Dtype::F16, &[3], vec![0.5, -1.25, 1e-3]);
        assert_eq!(t.data.len(), 6);
        let back = dense(&t, "x").unwrap().values;
        assert_eq!(back[..2], [0.5, -1.25]);
        assert!((back[2] - 1e-3).abs() < 1e-6);
        let short = pb::Tensor {
            data: t.data.slice(..5),
            ..t
        };
        assert!(dense(&short, "x")
            .unwrap_err()
            .to_string()
            .starts_with("x.data"));
    }

    #[test]
    fn rejects_mismatched_lengths_nan_and_unknown_dtype() {
        let t = pb::Tensor {
            shape: vec![2, 2],
            values: vec![1.0, 2.0, 3.0],
            ..Default::default()
        };
        assert!(dense(&t, "x")
            .unwrap_err()
            .to_string()
            .starts_with("x.values"));
        let t = pb::Tensor {
            shape: vec![2],
            values: vec![1.0, f32::NAN],
            ..Default::default()
        };
        assert!(dense(&t, "x")
            .unwrap_err()
            .to_string()
            .contains("element 1"));
        let t = pb::Tensor {
            shape: vec![1],
            dtype: 9,
            values: vec![1.0],
            ..Default::default()
        };
        assert!(dense(&t, "x")
            .unwrap_err()
            .to_string()
            .starts_with("x.dtype"));
        let t = pb::Tensor {
            shape: vec![u32::MAX, u32::MAX, u32::MAX],
            ..Default::default()
        };
        assert!(dense(&t, "x").is_err());
    }

    #[test]
    fn packed_and_u8_tensors_decode() {
        let t = tensor(&[3], &[0.5, -1.0, 2.0]);
        assert_eq!(dense(&t, "x").unwrap().values, vec![0.5, -1.0, 2.0]);
        let t = pb::Tensor {
            shape: vec![2],
            dtype: pb::Dtype::U8 as i32,
            data: Bytes::from_static(&[0, 255]),
            values: vec![],
        };
        assert_eq!(dense(&t, "x").unwrap().values, vec![0.0, 1.0]);
    }

    #[test]
    fn planner_kinds_round_trip_through_the_wire() {
        use crate::goal::PlannerKind;
        for kind in [PlannerKind::Lqr, PlannerKind::Cem, PlannerKind::Mpc] {
            assert_eq!(planner_kind(plan_method(kind)), Some(kind));
        }
        assert_eq!(planner_kind(pb::PlanMethod::Unspecified), None);
    }
}
