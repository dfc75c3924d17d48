//! Wire ↔ model conversions with validation: every malformed field becomes `INVALID_ARGUMENT` naming it.

use super::error::{Result, ServeError};
use super::pb;
use crate::env::Preprocess;
use bytes::Bytes;

/// Limits on decoded image size, so a small compressed file cannot claim gigabytes.
const MAX_IMAGE_SIDE: u32 = 8192;
const MAX_IMAGE_ALLOC: u64 = 512 << 20;
/// Largest tensor accepted, in elements (a 4 GiB message of u8 data).
const MAX_TENSOR_ELEMENTS: usize = 1 << 32;

/// A validated f32 tensor.
#[derive(Debug, Clone)]
pub struct Dense {
    pub shape: Vec<usize>,
    pub values: Vec<f32>,
}

/// Reads a wire tensor as f32 (u8 data scaled to [0, 1]); checks shape, length and finiteness.
pub fn dense(t: &pb::Tensor, field: &str) -> Result<Dense> {
    let shape: Vec<usize> = t.shape.iter().map(|&d| d as usize).collect();
    if shape.contains(&0) {
        return Err(ServeError::invalid(
            format!("{field}.shape"),
            format!("{shape:?} has a zero dimension"),
        ));
    }
    let count = shape.iter().try_fold(1usize, |acc, &d| acc.checked_mul(d));
    // No message can carry more elements than bytes; the cap also keeps `count * 4` from overflowing.
    let Some(count) = count.filter(|&c| !shape.is_empty() && c <= MAX_TENSOR_ELEMENTS) else {
        return Err(ServeError::invalid(
            format!("{field}.shape"),
            format!("{shape:?} is empty or too large"),
        ));
    };
    let dtype = pb::Dtype::try_from(t.dtype).map_err(|_| {
        ServeError::invalid(
            format!("{field}.dtype"),
            format!("unknown value {}", t.dtype),
        )
    })?;
    let values: Vec<f32> = if !t.data.is_empty() {
        match dtype {
            pb::Dtype::Unspecified | pb::Dtype::F32 => {
                if t.data.len() != count * 4 {
                    return Err(ServeError::invalid(
                        format!("{field}.data"),
                        format!(
                            "{} bytes, shape {shape:?} of f32 needs {}",
                            t.data.len(),
                            count * 4
                        ),
                    ));
                }
                t.data
                    .chunks_exact(4)
                    .map(|b| f32::from_le_bytes(b.try_into().expect("4 bytes")))
                    .collect()
            }
            pb::Dtype::U8 => {
                if t.data.len() != count {
                    return Err(ServeError::invalid(
                        format!("{field}.data"),
                        format!(
                            "{} bytes, shape {shape:?} of u8 needs {count}",
                            t.data.len()
                        ),
                    ));
                }
                t.data.iter().map(|&b| b as f32 / 255.0).collect()
            }
        }
    } else {
        if dtype == pb::Dtype::U8 {
            return Err(ServeError::invalid(
                format!("{field}.values"),
                "u8 tensors go in `data`",
            ));
        }
        if t.values.len() != count {
            return Err(ServeError::invalid(
                format!("{field}.values"),
                format!("{} values, shape {shape:?} needs {count}", t.values.len()),
            ));
        }
        t.values.clone()
    };
    if let Some(i) = values.iter().position(|v| !v.is_finite()) {
        return Err(ServeError::invalid(
            field,
            format!("element {i} is {}", values[i]),
        ));
    }
    Ok(Dense { shape, values })
}

/// An f32 wire tensor (packed `data`).
pub fn tensor(shape: &[usize], values: &[f32]) -> pb::Tensor {
    let mut data = Vec::with_capacity(values.len() * 4);
    for v in values {
        data.extend_from_slice(&v.to_le_bytes());
    }
    pb::Tensor {
        shape: shape.iter().map(|&d| d as u32).collect(),
        dtype: pb::Dtype::F32 as i32,
        data: Bytes::from(data),
        values: vec![],
    }
}

/// The model's input geometry.
#[derive(Debug, Clone, Copy)]
pub struct InputGeometry {
    pub stack: usize,
    pub height: usize,
    pub width: usize,
}

/// States from wire frames: `[N, c, H, W]` values in [0, 1]. Images are preprocessed with the model's
/// own preprocessing.
pub fn states(
    frames: &pb::Frames,
    field: &str,
    geo: InputGeometry,
    preprocess: Option<&Preprocess>,
    max_batch: usize,
) -> Result<(usize, Vec<f32>)> {
    let per_state = geo.stack * geo.height * geo.width;
    match &frames.source {
        None => Err(ServeError::invalid(field, "set `tensor` or `images`")),
        Some(pb::frames::Source::Tensor(t)) => {
            let field = format!("{field}.tensor");
            let d = dense(t, &field)?;
            let n = match d.shape[..] {
                [c, h, w] if (c, h, w) == (geo.stack, geo.height, geo.width) => 1,
                [n, c, h, w] if (c, h, w) == (geo.stack, geo.height, geo.width) => n,
                _ => {
                    return Err(ServeError::invalid(
                        format!("{field}.shape"),
                        format!(
                            "{:?}, the model takes [{c}, {h}, {w}] or [N, {c}, {h}, {w}]",
                            d.shape,
                            c = geo.stack,
                            h = geo.height,
                            w = geo.width
                        ),
                    ))
                }
            };
            if n > max_batch {
                return Err(ServeError::invalid(
                    format!("{field}.shape"),
                    format!("batch {n} is above the limit {max_batch}"),
                ));
            }
            debug_assert_eq!(d.values.len(), n * per_state);
            Ok((n, d.values))
        }
        Some(pb::frames::Source::Images(images)) => {
            let field = format!("{field}.images");
            let Some(pre) = preprocess else {
                return Err(ServeError::FailedPrecondition(
                    "this model was trained without an image preprocessing; send tensors".into(),
                ));
            };
            let count = images.images.len();
            if count == 0 || count % geo.stack != 0 {
                return Err(ServeError::invalid(
                    &field,
                    format!("{count} images; send c = {} images per state", geo.stack),
                ));
            }
            let n = count / geo.stack;
            if n > max_batch {
                return Err(ServeError::invalid(
                    &field,
                    format!("batch {n} is above the limit {max_batch}"),
                ));
            }
            let mut out = Vec::with_capacity(n * per_state);
            for (i, bytes) in images.images.iter().enumerate() {
                let rgb = decode_image(bytes)
                    .map_err(|reason| ServeError::invalid(format!("{field}[{i}]"), reason))?;
                out.extend(pre.apply(&rgb).into_iter().map(|v| v as f32 / 255.0));
            }
            Ok((n, out))
        }
    }
}

/// Decodes a PNG or JPEG with size limits.
pub fn decode_image(bytes: &[u8]) -> std::result::Result<image::RgbImage, String> {
    let mut reader = image::ImageReader::new(std::io::Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| e.to_string())?;
    if !matches!(
        reader.format(),
        Some(image::ImageFormat::Png | image::ImageFormat::Jpeg)
    ) {
        return Err("not a PNG or JPEG image".into());
    }
    let mut limits = image::Limits::default();
    limits.max_image_width = Some(MAX_IMAGE_SIDE);
    limits.max_image_height = Some(MAX_IMAGE_SIDE);
    limits.max_alloc = Some(MAX_IMAGE_ALLOC);
    reader.limits(limits);
    Ok(reader.decode().map_err(|e| e.to_string())?.to_rgb8())
}

/// Output frames `[lead..., c', H, W]` in the requested format.
pub fn decoded_frames(
    format: pb::FrameFormat,
    shape: &[usize],
    values: &[f32],
) -> pb::DecodedFrames {
    let n = shape.len();
    let (h, w) = (shape[n - 2], shape[n - 1]);
    match format {
        pb::FrameFormat::Unspecified | pb::FrameFormat::F32 => pb::DecodedFrames {
            tensor: Some(tensor(shape, values)),
            png: vec![],
        },
        pb::FrameFormat::U8 => pb::DecodedFrames {
            tensor: Some(pb::Tensor {
                shape: shape.iter().map(|&d| d as u32).collect(),
                dtype: pb::Dtype::U8 as i32,
                data: Bytes::from(
                    values
                        .iter()
                        .map(|v| (v.clamp(0.0, 1.0) * 255.0).round() as u8)
                        .collect::<Vec<u8>>(),
                ),
                values: vec![],
            }),
            png: vec![],
        },
        pb::FrameFormat::Png => pb::DecodedFrames {
            tensor: None,
            png: values
                .chunks_exact(h * w)
                .map(|plane| {
                    let img = crate::imageio::gray_from_unit(plane, h, w);
                    Bytes::from(crate::imageio::png_bytes(&image::DynamicImage::ImageLuma8(
                        img,
                    )))
                })
                .collect(),
        },
    }
}

/// Reads an enum field, naming it when the value is unknown.
pub fn enum_field<E: TryFrom<i32>>(value: i32, field: &str) -> Result<E> {
    E::try_from(value)
        .map_err(|_| ServeError::invalid(field, format!("unknown enum value {value}")))
}

#[cfg(test)]
mod tests {
    use super::*;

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
    fn truncated_png_is_an_error_not_a_panic() {
        let img = image::DynamicImage::ImageRgb8(image::RgbImage::new(40, 30));
        let png = crate::imageio::png_bytes(&img);
        assert!(decode_image(&png).is_ok());
        assert!(decode_image(&png[..png.len() / 2]).is_err());
        assert!(decode_image(b"GIF89a....").is_err());
    }
}
