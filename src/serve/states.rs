//! Input states and latents from the wire: tensors checked here, images checked from their headers here
//! and decoded and preprocessed by [`States::resolve`] on a compute thread.

use super::engine::Lane;
use super::error::{Result, ServeError};
use super::images::{self, DecodeLimits, MAX_IMAGE_SIDE};
use super::shape::{InputGeometry, ModelShape};
use crate::env::Preprocess;
use crate::wire::{dense, pb};
use bytes::Bytes;

/// Validated input states, `count` of them. Tensors arrive as values; images are only checked for
/// count here and are decoded and preprocessed by [`States::resolve`], on a compute thread.
#[derive(Debug, Clone)]
pub struct States {
    pub count: usize,
    source: StatesSource,
}

#[derive(Debug, Clone)]
enum StatesSource {
    Values(Vec<f32>),
    Images {
        field: String,
        images: Vec<Bytes>,
        preprocess: Preprocess,
    },
    /// Raw RGB frames `[count, h, w, 3]` as sent.
    Rgb {
        data: Bytes,
        count: usize,
        height: usize,
        width: usize,
        preprocess: Preprocess,
    },
}

impl States {
    /// The pool lane its work belongs in: PNG/JPEG decoding is the slow kind.
    pub fn lane(&self) -> Lane {
        match self.source {
            StatesSource::Images { .. } => Lane::Images,
            StatesSource::Values(_) | StatesSource::Rgb { .. } => Lane::Fast,
        }
    }

    /// The `[N, c, H, W]` values in [0, 1]. Decodes and preprocesses images (CPU work: call it on a
    /// compute thread) within `limits`; `stop` is asked between images.
    pub fn resolve(self, limits: &DecodeLimits, stop: &dyn Fn() -> bool) -> Result<Vec<f32>> {
        match self.source {
            StatesSource::Values(v) => Ok(v),
            StatesSource::Images {
                field,
                images,
                preprocess,
            } => {
                let headers = image_headers(&images, &field, limits)?;
                preprocess_all(&preprocess, images.len(), stop, |i| {
                    // Held until the frame is preprocessed: the decoded image lives that long.
                    let held = limits
                        .budget
                        .try_reserve(headers[i].decoded_bytes)
                        .ok_or_else(|| {
                            ServeError::busy(
                                format!(
                                    "other calls hold the daemon's decoded-image budget ({} MiB); retry",
                                    limits.budget.capacity() >> 20
                                ),
                                std::time::Duration::from_millis(100),
                            )
                        })?;
                    let rgb = images::decode(&images[i])
                        .map_err(|reason| ServeError::invalid(format!("{field}[{i}]"), reason))?;
                    Ok((rgb, Some(held)))
                })
            }
            StatesSource::Rgb {
                data,
                count,
                height,
                width,
                preprocess,
            } => {
                let per_frame = height * width * 3;
                preprocess_all(&preprocess, count, stop, |i| {
                    let frame = data[i * per_frame..(i + 1) * per_frame].to_vec();
                    let rgb = image::RgbImage::from_raw(width as u32, height as u32, frame)
                        .expect("sizes checked when the command was built");
                    // Already in the message: nothing to hold from the budget.
                    Ok((rgb, None))
                })
            }
        }
    }
}

/// Every image's header, checked against the per-request pixel limit and the process-wide budget
/// before any pixel is decoded.
fn image_headers(
    images: &[Bytes],
    field: &str,
    limits: &DecodeLimits,
) -> Result<Vec<images::Header>> {
    let headers: Vec<images::Header> = images
        .iter()
        .enumerate()
        .map(|(i, bytes)| {
            images::header(bytes)
                .map_err(|reason| ServeError::invalid(format!("{field}[{i}]"), reason))
        })
        .collect::<Result<_>>()?;
    let pixels: u64 = headers.iter().map(images::Header::pixels).sum();
    if pixels > limits.max_request_pixels {
        return Err(ServeError::invalid(
            field,
            format!(
                "the images declare {pixels} pixels in all, more than the {} a request may decode",
                limits.max_request_pixels
            ),
        ));
    }
    if let Some((i, h)) = headers
        .iter()
        .enumerate()
        .find(|(_, h)| h.decoded_bytes > limits.budget.capacity())
    {
        return Err(ServeError::invalid(
            format!("{field}[{i}]"),
            format!(
                "{}x{} decodes to {} MiB, more than the daemon's decoded-image budget of {} MiB",
                h.width,
                h.height,
                h.decoded_bytes >> 20,
                limits.budget.capacity() >> 20
            ),
        ));
    }
    Ok(headers)
}

/// Preprocesses `count` frames, fetching each with `frame(i)` together with the budget reservation it
/// holds, released once the frame is preprocessed; `stop` is asked before each.
fn preprocess_all<'a>(
    preprocess: &Preprocess,
    count: usize,
    stop: &dyn Fn() -> bool,
    frame: impl Fn(usize) -> Result<(image::RgbImage, Option<images::Reservation<'a>>)>,
) -> Result<Vec<f32>> {
    let mut out = Vec::with_capacity(count * preprocess.height * preprocess.width);
    for i in 0..count {
        if stop() {
            return Err(ServeError::Cancelled);
        }
        let (rgb, _held) = frame(i)?;
        out.extend(preprocess.apply(&rgb).into_iter().map(|v| v as f32 / 255.0));
    }
    Ok(out)
}

/// States from wire frames, `[N, c, H, W]`. Images are preprocessed with the model's own
/// preprocessing when resolved.
pub fn states(
    frames: &pb::Frames,
    field: &str,
    geo: InputGeometry,
    preprocess: Option<&Preprocess>,
    max_batch: usize,
) -> Result<States> {
    let per_state = geo.stack * geo.height * geo.width;
    match &frames.source {
        None => Err(ServeError::invalid(
            field,
            "set `tensor`, `images` or `rgb`",
        )),
        Some(pb::frames::Source::Rgb(t)) => {
            rgb_states(t, &format!("{field}.rgb"), geo, preprocess, max_batch)
        }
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
            check_batch(n, max_batch, &format!("{field}.shape"))?;
            debug_assert_eq!(d.values.len(), n * per_state);
            Ok(States {
                count: n,
                source: StatesSource::Values(d.values),
            })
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
            check_batch(n, max_batch, &field)?;
            Ok(States {
                count: n,
                source: StatesSource::Images {
                    field,
                    images: images.images.clone(),
                    preprocess: *pre,
                },
            })
        }
    }
}

/// Raw RGB u8 camera frames `[k, H, W, 3]` or `[H, W, 3]`-stacks as states of `c` frames each.
fn rgb_states(
    t: &pb::Tensor,
    field: &str,
    geo: InputGeometry,
    preprocess: Option<&Preprocess>,
    max_batch: usize,
) -> Result<States> {
    let Some(pre) = preprocess else {
        return Err(ServeError::FailedPrecondition(
            "this model was trained without an image preprocessing; send tensors".into(),
        ));
    };
    if t.dtype != pb::Dtype::U8 as i32 || t.data.is_empty() {
        return Err(ServeError::invalid(
            format!("{field}.dtype"),
            "raw frames are u8 RGB in `data`",
        ));
    }
    let shape: Vec<usize> = t.shape.iter().map(|&d| d as usize).collect();
    let (k, h, w) = match shape[..] {
        [k, h, w, 3] => (k, h, w),
        _ => {
            return Err(ServeError::invalid(
                format!("{field}.shape"),
                format!("{shape:?}, raw frames are [N·c, H, W, 3]"),
            ))
        }
    };
    let side = MAX_IMAGE_SIDE as usize;
    if k == 0 || h == 0 || w == 0 || h > side || w > side || k % geo.stack != 0 {
        return Err(ServeError::invalid(
            format!("{field}.shape"),
            format!(
                "{shape:?}: need a multiple of c = {} frames, sides within 1..={side}",
                geo.stack
            ),
        ));
    }
    let bytes = k.checked_mul(h * w * 3);
    if bytes != Some(t.data.len()) {
        return Err(ServeError::invalid(
            format!("{field}.data"),
            format!(
                "{} bytes, shape {shape:?} needs {}",
                t.data.len(),
                k * h * w * 3
            ),
        ));
    }
    let n = k / geo.stack;
    check_batch(n, max_batch, &format!("{field}.shape"))?;
    Ok(States {
        count: n,
        source: StatesSource::Rgb {
            data: t.data.clone(),
            count: k,
            height: h,
            width: w,
            preprocess: *pre,
        },
    })
}

pub(crate) fn check_batch(n: usize, max_batch: usize, field: &str) -> Result<()> {
    if n > max_batch {
        return Err(ServeError::invalid(
            field,
            format!("batch {n} is above the limit {max_batch}"),
        ));
    }
    Ok(())
}

/// Latents `[L]` or `[N, L]` from a required wire tensor: `(N, values)`.
pub fn latents(
    t: Option<&pb::Tensor>,
    field: &str,
    latent: usize,
    max_batch: usize,
) -> Result<(usize, Vec<f32>)> {
    let t = t.ok_or_else(|| ServeError::invalid(field, "required"))?;
    let d = dense(t, field)?;
    let n = match d.shape[..] {
        [x] if x == latent => 1,
        [n, x] if x == latent => n,
        _ => {
            return Err(ServeError::invalid(
                format!("{field}.shape"),
                format!("{:?}, the latent is [{latent}] or [N, {latent}]", d.shape),
            ))
        }
    };
    check_batch(n, max_batch, &format!("{field}.shape"))?;
    Ok((n, d.values))
}

/// One frame of a Control session: `[H, W]` values of the model's input, resolved in the pool.
pub fn control_frame(obs: &pb::Observation, model: &ModelShape) -> Result<States> {
    let frame = obs
        .frame
        .as_ref()
        .ok_or_else(|| ServeError::invalid("frame", "required after the setup message"))?;
    let one = InputGeometry {
        stack: 1,
        ..model.input
    };
    states(frame, "frame", one, model.preprocess.as_ref(), 1)
}
