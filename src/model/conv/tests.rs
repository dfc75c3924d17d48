use super::matmul::{gemm, Operand};
use super::unfold::*;
use super::*;
use candle_core::{DType, Var};

fn rand(shape: &[usize], seed: u64) -> Tensor {
    use rand::{Rng, SeedableRng};
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let n: usize = shape.iter().product();
    let v: Vec<f32> = (0..n).map(|_| rng.random_range(-1.0..1.0)).collect();
    Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
}

fn max_abs(t: &Tensor) -> f32 {
    let max = t.abs().unwrap().flatten_all().unwrap().max(0).unwrap();
    max.to_scalar::<f32>().unwrap()
}

fn max_rel(a: &Tensor, b: &Tensor) -> f32 {
    max_abs(&(a - b).unwrap()) / max_abs(b).max(1e-12)
}

#[test]
fn gemm_paths_equal_the_textbook_product() {
    use rand::{Rng, SeedableRng};
    let mut rng = rand::rngs::StdRng::seed_from_u64(5);
    // Split along k, split into column blocks (both only with > 1 thread), and one plain gemm.
    for (m, n, k) in [(3, 5, 9000), (4, 5000, 7), (3, 4, 5)] {
        let a: Vec<f64> = (0..m * k).map(|_| rng.random_range(-1.0..1.0)).collect();
        let b: Vec<f64> = (0..k * n).map(|_| rng.random_range(-1.0..1.0)).collect();
        // The same matrices stored transposed.
        let at: Vec<f64> = (0..m * k).map(|i| a[(i % m) * k + i / m]).collect();
        let bt: Vec<f64> = (0..k * n).map(|i| b[(i % k) * n + i / k]).collect();
        let expected: Vec<f64> = (0..m * n)
            .map(|i| (0..k).map(|d| a[(i / n) * k + d] * b[d * n + i % n]).sum())
            .collect();
        for (lhs, rhs) in [
            (Operand::row_major(&a, k), Operand::row_major(&b, n)),
            (Operand::transposed(&at, m), Operand::transposed(&bt, k)),
        ] {
            let got = gemm(lhs, rhs, (m, n, k));
            let worst = got
                .iter()
                .zip(&expected)
                .map(|(g, e)| (g - e).abs())
                .fold(0.0, f64::max);
            assert!(worst < 1e-9, "({m}, {n}, {k}): {worst}");
        }
    }
}

/// A layer run in a precision.
type LayerIn<'a> = &'a dyn Fn(&Tensor, Precision) -> Tensor;

/// A layer's output and the gradients of a random functional of it with respect to x, the
/// weight and the bias, in `precision`.
fn output_and_gradients(
    forward: LayerIn,
    x: &Var,
    weight: &Var,
    bias: &Var,
    precision: Precision,
) -> Vec<Tensor> {
    with_gradients(forward(x.as_tensor(), precision), [x, weight, bias])
}

/// `y` and the gradients of the random functional `sum(y ⊙ probe)` in `vars`.
fn with_gradients<'a>(y: Tensor, vars: impl IntoIterator<Item = &'a Var>) -> Vec<Tensor> {
    let probe = gradient_probe(&y);
    let grads = (&y * &probe)
        .unwrap()
        .sum_all()
        .unwrap()
        .backward()
        .unwrap();
    let mut out = vec![y];
    out.extend(vars.into_iter().map(|v| grads.get(v).unwrap().clone()));
    out
}

/// The random functional's weights on a layer's output.
fn gradient_probe(y: &Tensor) -> Tensor {
    rand(y.dims(), 77)
}

/// The bias gradient of a channel-major output `[oc, n, h, w]` is a sum over n·h·w terms of
/// either sign; its rounding error scales with the terms' magnitudes, not with the sum, which
/// cancels (a one-channel output's bias gradient is one such sum). Their largest per-channel
/// sum, `|probe ⊙ act'|` with `act'` taken from the exact output `y`.
fn bias_gradient_terms(y: &Tensor, activation: Activation) -> f32 {
    let slope = match activation {
        Activation::Identity => y.ones_like().unwrap(),
        Activation::Sigmoid => (y * (1.0 - y).unwrap()).unwrap(),
        other => panic!("no slope for {other:?} here"),
    };
    let terms = (gradient_probe(y) * slope).unwrap().abs().unwrap();
    let per_channel = terms.flatten_from(1).unwrap().sum(1).unwrap();
    max_abs(&per_channel)
}

#[test]
fn onednn_layers_agree_with_f32_within_their_rounding() {
    let here = Precision::onednn_ones_here("onednn_layers_agree_with_f32_within_their_rounding");
    let g = ConvGeometry::HALVING;
    // Smooth activations: a ReLU's gradient flips where rounding moves an output across 0.
    const CONV_ACTIVATION: Activation = Activation::Identity;
    const DECONV_ACTIVATION: Activation = Activation::Sigmoid;
    // (N, IC, OC, H, W): a small odd one, one whose products oneDNN blocks, and two with a
    // one-channel image (the convolution's input, as the encoder's first layer; the transposed
    // one's output, as the decoder's last), whose slow passes both oneDNN precisions leave to the gemm.
    let shapes = [
        (2, 3, 5, 7, 9),
        (4, 16, 32, 16, 16),
        (3, 1, 32, 16, 12),
        (3, 32, 1, 8, 6),
    ];
    for (i, (n, ic, oc, h, w)) in shapes.into_iter().enumerate() {
        let seed = 10 * i as u64;
        let x = Var::from_tensor(&rand(&[ic, n, h, w], seed)).unwrap();
        let conv_w = Var::from_tensor(&rand(&[oc, ic, 4, 4], seed + 1)).unwrap();
        let deconv_w = Var::from_tensor(&rand(&[ic, oc, 4, 4], seed + 2)).unwrap();
        let b = Var::from_tensor(&rand(&[oc], seed + 3)).unwrap();
        let conv = |x: &Tensor, p: Precision| {
            let mut layer =
                Conv2d::from_tensors(conv_w.as_tensor().clone(), b.as_tensor().clone(), g);
            layer.set_precision(p);
            layer.forward_cm(x, CONV_ACTIVATION).unwrap()
        };
        let deconv = |x: &Tensor, p: Precision| {
            let mut layer = ConvTranspose2d::from_tensors(
                deconv_w.as_tensor().clone(),
                b.as_tensor().clone(),
                g,
            );
            layer.set_precision(p);
            layer.forward_cm(x, (1, 0), DECONV_ACTIVATION).unwrap()
        };
        let cases: [(&str, LayerIn, &Var, Activation); 2] = [
            ("conv", &conv, &conv_w, CONV_ACTIVATION),
            ("deconv", &deconv, &deconv_w, DECONV_ACTIVATION),
        ];
        // The passes that are the built-in gemm's own arithmetic ([`few_image_channels`]).
        let built_in = |name: &str, what: &str| match name {
            "conv" => ic <= 2 && what == "grad weight",
            _ => oc <= 2 && (what == "grad weight" || what == "output"),
        };
        for precision in here.iter().copied() {
            let bf16 = precision == Precision::Bf16;
            let f32_weight_gradient =
                precision.onednn().map(|c| c.weight_gradient()) == Some(onednn::Compute::F32);
            for (name, forward, weight, activation) in cases {
                let exact = output_and_gradients(forward, &x, weight, &b, Precision::F32);
                let other = output_and_gradients(forward, &x, weight, &b, precision);
                // What went through bf16: the convolution's gradients take `probe` itself (an
                // identity activation) and its bias gradient sums it in f32; the transposed
                // one's gradients take the sigmoid's slope at its output, so they are rounded
                // where that is.
                let rounded_output = bf16 && !built_in(name, "output");
                let rounded = |what: &str| {
                    bf16 && !built_in(name, what)
                        && match (name, what) {
                            ("conv", "grad weight") => !f32_weight_gradient,
                            ("conv", "grad bias") => false,
                            ("deconv", "grad weight") => rounded_output || !f32_weight_gradient,
                            ("deconv", "grad bias") => rounded_output,
                            _ => true,
                        }
                };
                for (what, (r, e)) in ["output", "grad x", "grad weight", "grad bias"]
                    .into_iter()
                    .zip(other.iter().zip(&exact))
                {
                    let rel = if what == "grad bias" {
                        max_abs(&(r - e).unwrap()) / bias_gradient_terms(&exact[0], activation)
                    } else {
                        max_rel(r, e)
                    };
                    let case = (precision, name, what, (n, ic, oc, h, w));
                    // bf16 keeps 8 significant bits: each operand is off by up to 2^-9
                    // relative. oneDNN's f32 differs from the gemm only in the order of the sums.
                    let tolerance = if rounded(what) { 1e-2 } else { 1e-5 };
                    assert!(rel < tolerance, "{case:?}: {rel}");
                    if rounded(what) {
                        assert!(rel > 0.0, "{case:?}: bf16 gave f32's result exactly");
                    }
                    if built_in(name, what) {
                        assert_eq!(rel, 0.0, "{case:?}: not the built-in gemm's result");
                    }
                }
            }
        }
    }
}

/// A layer whose passes oneDNN runs in its channel-blocked layouts: 32 → 64 channels, 16×16 → 8×8.
fn blocked_layer(compute: onednn::Compute) -> onednn::ConvShape {
    onednn::ConvShape {
        n: 3,
        ic: 32,
        oc: 64,
        h: 16,
        w: 16,
        oh: 8,
        ow: 8,
        kernel: 4,
        stride: 2,
        padding: 1,
        compute,
    }
}

/// The layers' blocked paths ([`onednn::stage_gradient`], and the forward epilogue, which makes
/// the same layout check) only run where oneDNN picks its channel-blocked layouts; a change that
/// made it pick another (or compare descriptors wrongly) would fall back silently and only be
/// slower.
#[test]
fn onednn_gradients_are_staged_in_channel_blocked_layouts() {
    let here =
        Precision::onednn_ones_here("onednn_gradients_are_staged_in_channel_blocked_layouts");
    for precision in here {
        let compute = precision.onednn().expect("a oneDNN precision");
        let shape = blocked_layer(compute);
        let len = |c: usize, plane: usize| c * shape.n * plane;
        for (role, channels, plane) in [
            (onednn::Role::Output, shape.oc, 64),
            (onednn::Role::Image, shape.ic, 256),
        ] {
            let grad = vec![0.5f32; len(channels, plane)];
            let staged =
                onednn::stage_gradient(shape, role, &grad, &grad, Activation::Identity).unwrap();
            let staged = staged.unwrap_or_else(|| {
                panic!("{precision}, {role:?}: not staged in a channel-blocked layout")
            });
            // Every element is 0.5 (exact in bf16): the bias gradient is the count.
            assert!(staged
                .bias
                .iter()
                .all(|&b| b == 0.5 * (shape.n * plane) as f32));
        }
    }
}

/// A layer's forward pass keeps its input as oneDNN reordered it (both passes that give a
/// layer's output), and the weight gradient read from that copy is the one read from the plain
/// input, bit for bit; where the weight gradient runs in another operand type there is no copy.
#[test]
fn onednn_keeps_the_reordered_input_for_the_weight_gradient() {
    let here =
        Precision::onednn_ones_here("onednn_keeps_the_reordered_input_for_the_weight_gradient");
    let values = |t: Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    for precision in here {
        let compute = precision.onednn().expect("a oneDNN precision");
        let shape = blocked_layer(compute);
        let (image, output) = (rand(&[32, 3, 16, 16], 1), rand(&[64, 3, 8, 8], 2));
        let weight = values(rand(&[64, 32, 4, 4], 3));
        let (image, output) = (values(image), values(output));
        for (pass, x, bias, other) in [
            (onednn::LayerPass::Forward, &image, 64, &output),
            (onednn::LayerPass::BackwardData, &output, 32, &image),
        ] {
            let bias = vec![0.25f32; bias];
            let epilogue = onednn::Epilogue {
                bias: &bias,
                act: Activation::Relu,
            };
            let weight_in = onednn::Input::Plain(&weight);
            let (_, kept) =
                onednn::layer_forward(shape, pass, (x, weight_in), epilogue, (None, None)).unwrap();
            let case = (precision, pass);
            if compute.weight_gradient() != compute {
                assert!(kept.is_none(), "{case:?}: a copy of no use");
                continue;
            }
            let kept = kept.unwrap_or_else(|| panic!("{case:?}: the reordered input not kept"));
            let plain = onednn::Input::Plain(x);
            let from_kept = onednn::Input::Kept(x, &kept);
            let other = onednn::Input::Plain(other);
            let gradient = |x| match pass {
                onednn::LayerPass::Forward => onednn::conv_backward_weights(shape, x, other),
                onednn::LayerPass::BackwardData => onednn::conv_backward_weights(shape, other, x),
            };
            assert_eq!(
                gradient(from_kept).unwrap(),
                gradient(plain).unwrap(),
                "{case:?}"
            );
        }
    }
}

/// A layer told its weight no longer changes gives the same output from the copies it keeps
/// (the same reorder made once), makes them once (one layout a layer for its forward pass),
/// and a layer not told so keeps none.
#[test]
fn packed_weights_are_made_once_and_give_the_same_layers() {
    let here = Precision::onednn_ones_here("packed_weights_are_made_once_and_give_the_same_layers");
    let g = ConvGeometry {
        kernel: 4,
        stride: 2,
        padding: 1,
    };
    let values = |t: Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    for precision in here {
        let (x, y) = (rand(&[32, 3, 16, 16], 1), rand(&[64, 3, 8, 8], 2));
        let conv = |packed: bool| {
            let mut l = Conv2d::from_tensors(rand(&[64, 32, 4, 4], 3), rand(&[64], 4), g);
            l.set_precision(precision);
            if packed {
                l.keep_packed_weight();
            }
            l
        };
        let deconv = |packed: bool| {
            let mut l = ConvTranspose2d::from_tensors(rand(&[64, 32, 4, 4], 5), rand(&[32], 6), g);
            l.set_precision(precision);
            if packed {
                l.keep_packed_weight();
            }
            l
        };
        let (plain, packed) = (conv(false), conv(true));
        let expected = values(plain.forward_cm(&x, Activation::Relu).unwrap());
        for _ in 0..3 {
            let got = values(packed.forward_cm(&x, Activation::Relu).unwrap());
            assert_eq!(got, expected, "{precision}: conv from its packed weight");
        }
        assert_eq!(
            packed.packed_weight().unwrap().copies(),
            1,
            "{precision}: conv"
        );
        assert!(plain.packed_weight().is_none());
        let (plain, packed) = (deconv(false), deconv(true));
        let expected = values(plain.forward_cm(&y, (0, 0), Activation::Sigmoid).unwrap());
        for _ in 0..3 {
            let got = values(packed.forward_cm(&y, (0, 0), Activation::Sigmoid).unwrap());
            assert_eq!(got, expected, "{precision}: deconv from its packed weight");
        }
        assert_eq!(
            packed.packed_weight().unwrap().copies(),
            1,
            "{precision}: deconv"
        );
    }
}

#[test]
fn onednn_convolutions_run_on_several_threads_at_once() {
    let here = Precision::onednn_ones_here("onednn_convolutions_run_on_several_threads_at_once");
    for precision in here {
        // The decoder's layers as their adjoint convolutions, (in, out, image size), on a
        // batch of 121 frames (a 120-step Predict): Debian's oneDNN shares one scratch memory
        // among all primitives unless told otherwise, and the daemon crashed on this.
        for (ic, oc, h) in [(1, 32, 64), (32, 64, 32), (64, 64, 16), (64, 128, 8)] {
            let shape = onednn::ConvShape {
                n: 121,
                ic,
                oc,
                h,
                w: h,
                oh: h / 2,
                ow: h / 2,
                kernel: 4,
                stride: 2,
                padding: 1,
                compute: precision.onednn().unwrap(),
            };
            let values = |t: Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            let gy = values(rand(&[oc, shape.n, h / 2, h / 2], 5));
            let weight = values(rand(&[oc, ic, 4, 4], 6));
            let (gy_in, weight_in) = (onednn::Input::Plain(&gy), onednn::Input::Plain(&weight));
            let alone = onednn::conv_backward_data(shape, gy_in, weight_in, (None, None)).unwrap();
            let together: Vec<Vec<Vec<f32>>> = std::thread::scope(|scope| {
                let runs: Vec<_> = (0..2)
                    .map(|_| {
                        scope.spawn(|| {
                            (0..10)
                                .map(|_| {
                                    onednn::conv_backward_data(
                                        shape,
                                        gy_in,
                                        weight_in,
                                        (None, None),
                                    )
                                    .unwrap()
                                })
                                .collect()
                        })
                    })
                    .collect();
                runs.into_iter().map(|r| r.join().unwrap()).collect()
            });
            for out in together.iter().flatten() {
                let worst = out
                    .iter()
                    .zip(&alone)
                    .map(|(a, b)| (a - b).abs())
                    .fold(0f32, f32::max);
                assert!(
                    worst < 1e-5,
                    "{precision} {shape:?}: {worst} off when run at once"
                );
            }
        }
    }
}

const ACTIVATIONS: [Activation; 3] = [Activation::Identity, Activation::Relu, Activation::Sigmoid];

/// The activation in candle's own ops, the reference for the fused layers.
fn candle_act(t: Tensor, act: Activation) -> Tensor {
    match act {
        Activation::Identity => t,
        Activation::Relu => t.relu().unwrap(),
        Activation::Sigmoid => candle_nn::ops::sigmoid(&t).unwrap(),
    }
}

const SHAPES: [(usize, usize, usize, usize, usize); 6] = [
    // (N, IC, OC, H, W)
    (2, 2, 3, 8, 8),
    (3, 1, 4, 7, 9),
    (1, 3, 2, 5, 5),
    (2, 4, 4, 6, 11),
    (1, 2, 2, 2, 7),
    // A frame layer's one channel (the frame kernel, `frame.rs`), from more than a block of 4.
    (2, 5, 1, 4, 6),
];

/// Unfoldings over strides, paddings, kernels and sizes with and without remainders, odd and
/// even widths among them.
fn unfoldings() -> Vec<Unfold> {
    let mut all = Vec::new();
    for (k, s, p) in [
        (4usize, 2usize, 1usize),
        (3, 1, 1),
        (2, 2, 0),
        (3, 3, 2),
        (4, 2, 2),
        (5, 2, 1),
    ] {
        for (h, w, n, c) in [
            (8usize, 8usize, 2, 3),
            (7, 9, 1, 2),
            (5, 6, 3, 1),
            (2, 3, 1, 1),
            (6, 17, 2, 2),
            (3, 32, 1, 1),
        ] {
            let Some((oh, ow)) = (h + 2 * p)
                .checked_sub(k)
                .zip((w + 2 * p).checked_sub(k))
                .map(|(a, b)| (a / s + 1, b / s + 1))
            else {
                continue;
            };
            let g = ConvGeometry {
                kernel: k,
                stride: s,
                padding: p,
            };
            all.push(Unfold {
                g,
                c,
                n,
                h,
                w,
                oh,
                ow,
            });
        }
    }
    all
}

/// For each entry of `u`'s column matrix, its index there and the image index it reads, if the
/// tap lands inside the image.
fn taps(u: &Unfold) -> impl Iterator<Item = (usize, Option<usize>)> + '_ {
    let (k, s, p) = (u.g.kernel, u.g.stride, u.g.padding);
    let ncols = u.cols_shape().1;
    column_entries(u.c, u.n, k, u.oh, u.ow).map(move |(ci, ni, kh, kw, y, x)| {
        let (iy, ix) = (
            (y * s + kh) as isize - p as isize,
            (x * s + kw) as isize - p as isize,
        );
        let col = (ci * k * k + kh * k + kw) * ncols + (ni * u.oh + y) * u.ow + x;
        let inside = (0..u.h as isize).contains(&iy) && (0..u.w as isize).contains(&ix);
        let pixel = || ((ci * u.n + ni) * u.h + iy as usize) * u.w + ix as usize;
        (col, inside.then(pixel))
    })
}

/// im2col against the textbook gather (every tap the pixel it reads, zero in the padding); exact.
#[test]
fn im2col_is_the_textbook_gather() {
    for u in unfoldings() {
        let x: Vec<f64> = (0..u.c * u.n * u.h * u.w).map(|i| i as f64 + 1.0).collect();
        let (rows, ncols) = u.cols_shape();
        let mut expected = vec![0.0; rows * ncols];
        for (col, pixel) in taps(&u) {
            expected[col] = pixel.map_or(0.0, |i| x[i]);
        }
        assert_eq!(u.im2col(&x), expected, "{u:?}");
    }
}

/// col2im against the textbook scatter (every tap added into the pixel it reads); exact, the
/// sums being of small integers.
#[test]
fn col2im_is_the_adjoint_scatter() {
    for u in unfoldings() {
        let (rows, ncols) = u.cols_shape();
        let cols: Vec<f64> = (0..rows * ncols).map(|i| (i % 13) as f64 - 6.0).collect();
        let mut expected = vec![0.0; u.c * u.n * u.h * u.w];
        for (col, pixel) in taps(&u) {
            if let Some(i) = pixel {
                expected[i] += cols[col];
            }
        }
        assert_eq!(u.col2im(&cols), expected, "{u:?}");
    }
}

/// Every (channel, image, kh, kw, oh, ow) of a column matrix.
fn column_entries(
    c: usize,
    n: usize,
    k: usize,
    oh: usize,
    ow: usize,
) -> impl Iterator<Item = (usize, usize, usize, usize, usize, usize)> {
    (0..c).flat_map(move |ci| {
        (0..n).flat_map(move |ni| {
            (0..k * k).flat_map(move |t| {
                (0..oh * ow).map(move |o| (ci, ni, t / k, t % k, o / ow, o % ow))
            })
        })
    })
}

#[test]
fn conv2d_matches_candle_forward_and_gradients() {
    let g = ConvGeometry::HALVING;
    for (i, &(n, ic, oc, h, w)) in SHAPES.iter().enumerate() {
        let x = Var::from_tensor(&rand(&[n, ic, h, w], i as u64)).unwrap();
        let wt = Var::from_tensor(&rand(&[oc, ic, 4, 4], 100 + i as u64)).unwrap();
        let b = Var::from_tensor(&rand(&[oc], 200 + i as u64)).unwrap();
        let layer = Conv2d::from_tensors(wt.as_tensor().clone(), b.as_tensor().clone(), g);
        let act = ACTIVATIONS[i % 3];
        let ours = layer
            .forward_cm(&x.transpose(0, 1).unwrap().contiguous().unwrap(), act)
            .unwrap()
            .transpose(0, 1)
            .unwrap();
        let theirs = candle_act(
            x.conv2d(&wt, 1, 2, 1, 1)
                .unwrap()
                .broadcast_add(&b.reshape((1, oc, 1, 1)).unwrap())
                .unwrap(),
            act,
        );
        assert_eq!(ours.dims(), theirs.dims());
        assert!(max_rel(&ours, &theirs) < 1e-5, "forward {:?}", SHAPES[i]);
        // Gradients of a random linear functional of the output.
        let probe = rand(ours.dims(), 300 + i as u64);
        let g_ours = (ours * &probe)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        // candle 0.11's own conv2d backward fails on some odd sizes ("shape mismatch in add"); there
        // only the finite-difference check below vouches for our gradient.
        let Ok(g_theirs) = (theirs * &probe).unwrap().sum_all().unwrap().backward() else {
            assert!(
                h % 2 == 1 || w % 2 == 1,
                "candle backward failed on even shape {:?}",
                SHAPES[i]
            );
            continue;
        };
        for v in [&x, &wt, &b] {
            let (a, c) = (g_ours.get(v).unwrap(), g_theirs.get(v).unwrap());
            assert!(
                max_rel(a, c) < 1e-5,
                "grad {:?} rel {}",
                SHAPES[i],
                max_rel(a, c)
            );
        }
    }
}

#[test]
fn conv_transpose_matches_candle_forward_and_gradients() {
    let g = ConvGeometry::HALVING;
    for (i, &(n, ic, oc, h, w)) in SHAPES.iter().enumerate() {
        for out_pad in [(0, 0), (1, 1), (1, 0)] {
            let x = Var::from_tensor(&rand(&[n, ic, h, w], i as u64)).unwrap();
            let wt = Var::from_tensor(&rand(&[ic, oc, 4, 4], 100 + i as u64)).unwrap();
            let b = Var::from_tensor(&rand(&[oc], 200 + i as u64)).unwrap();
            let layer =
                ConvTranspose2d::from_tensors(wt.as_tensor().clone(), b.as_tensor().clone(), g);
            let act = ACTIVATIONS[(i + out_pad.0 + 2 * out_pad.1) % 3];
            let ours = layer
                .forward_cm(
                    &x.transpose(0, 1).unwrap().contiguous().unwrap(),
                    out_pad,
                    act,
                )
                .unwrap()
                .transpose(0, 1)
                .unwrap();
            // candle takes one output padding for both axes: compute with the larger and crop.
            let (oh, ow) = (
                g.transpose_out(h) + out_pad.0,
                g.transpose_out(w) + out_pad.1,
            );
            let theirs = candle_act(
                x.conv_transpose2d(&wt, 1, out_pad.0.max(out_pad.1), 2, 1)
                    .unwrap()
                    .narrow(2, 0, oh)
                    .unwrap()
                    .narrow(3, 0, ow)
                    .unwrap()
                    .broadcast_add(&b.reshape((1, oc, 1, 1)).unwrap())
                    .unwrap(),
                act,
            );
            assert_eq!(ours.dims(), theirs.dims());
            assert!(
                max_rel(&ours, &theirs) < 1e-5,
                "forward {:?} {out_pad:?}",
                SHAPES[i]
            );
            let probe = rand(ours.dims(), 300 + i as u64);
            let g_ours = (ours * &probe)
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap();
            let g_theirs = (theirs * &probe)
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap();
            for v in [&x, &wt, &b] {
                let (a, c) = (g_ours.get(v).unwrap(), g_theirs.get(v).unwrap());
                assert!(
                    max_rel(a, c) < 1e-5,
                    "grad {:?} {out_pad:?}: {}",
                    SHAPES[i],
                    max_rel(a, c)
                );
            }
        }
    }
}

#[test]
fn finite_difference_gradient_check() {
    // f64 so the central difference is accurate.
    let g = ConvGeometry::HALVING;
    let x = rand(&[2, 2, 6, 5], 7).to_dtype(DType::F64).unwrap();
    let w0 = rand(&[3, 2, 4, 4], 8).to_dtype(DType::F64).unwrap();
    let t0 = rand(&[3, 2, 4, 4], 9).to_dtype(DType::F64).unwrap();
    let bias = Tensor::zeros(3, DType::F64, &Device::Cpu).unwrap();
    let cm = x.transpose(0, 1).unwrap().contiguous().unwrap();
    let loss = |wc: &Tensor, wt: &Tensor| {
        let conv = Conv2d::from_tensors(wc.clone(), bias.clone(), g);
        let y = conv.forward_cm(&cm, Activation::Relu).unwrap();
        let tconv = ConvTranspose2d::from_tensors(
            wt.clone(),
            Tensor::zeros(2, DType::F64, &Device::Cpu).unwrap(),
            g,
        );
        let z = tconv.forward_cm(&y, (0, 1), Activation::Identity).unwrap();
        z.sqr().unwrap().sum_all().unwrap()
    };
    let wc = Var::from_tensor(&w0).unwrap();
    let wt = Var::from_tensor(&t0).unwrap();
    let grads = loss(wc.as_tensor(), wt.as_tensor()).backward().unwrap();
    let eps = 1e-6;
    for (var, base, other_is_conv) in [(&wc, &w0, false), (&wt, &t0, true)] {
        let analytic: Vec<f64> = grads
            .get(var)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let flat: Vec<f64> = base.flatten_all().unwrap().to_vec1().unwrap();
        for idx in [0, 5, 17, 40, 77] {
            let bump = |d: f64| {
                let mut v = flat.clone();
                v[idx] += d;
                let t = Tensor::from_vec(v, base.dims(), &Device::Cpu).unwrap();
                let l = if other_is_conv {
                    loss(&w0, &t)
                } else {
                    loss(&t, &t0)
                };
                l.to_scalar::<f64>().unwrap()
            };
            let numeric = (bump(eps) - bump(-eps)) / (2.0 * eps);
            let tol = 1e-5 * numeric.abs().max(1.0);
            assert!(
                (numeric - analytic[idx]).abs() < tol,
                "idx {idx}: {numeric} vs {}",
                analytic[idx]
            );
        }
    }
}

/// A stack of layers run on feature maps, each output linked where `link` and the next layer say
/// so, with the maps it handed on linked.
type Stack<'a> = &'a dyn Fn(&Tensor, bool, Precision) -> (Tensor, Vec<bool>);

/// The layers of `params` (weight, bias) in `precision`.
fn stack_layers<K>(params: &[(Var, Var)], precision: Precision) -> Vec<ConvLayer<K>> {
    let layer = |(w, b): &(Var, Var)| {
        let (w, b) = (w.as_tensor().clone(), b.as_tensor().clone());
        let mut layer = ConvLayer::from_tensors(w, b, ConvGeometry::HALVING);
        layer.set_precision(precision);
        layer
    };
    params.iter().map(layer).collect()
}

/// `layers` run on `x` by `step(layer, map, i, link)`, each output linked where `link` is set
/// and the next layer takes it so; the output and which maps were handed on linked.
fn run_stack<L>(
    layers: &[L],
    x: &Tensor,
    link: bool,
    takes_linked_input: impl Fn(&L) -> bool,
    step: impl Fn(&L, &FeatureMap, usize, bool) -> Result<FeatureMap>,
) -> (Tensor, Vec<bool>) {
    let (mut map, mut linked) = (FeatureMap::plain(x.clone()), Vec::new());
    for (i, layer) in layers.iter().enumerate() {
        let next = layers.get(i + 1).is_some_and(&takes_linked_input);
        map = step(layer, &map, i, link && next).unwrap();
        linked.push(map.is_linked());
    }
    (map.into_plain().unwrap(), linked)
}

/// A random variable of `shape`.
fn var(shape: &[usize], seed: u64) -> Var {
    Var::from_tensor(&rand(shape, seed)).unwrap()
}

/// Each layer's weight and bias.
type StackParams = Vec<(Var, Var)>;

/// The weights and biases of an encoder's convolutions (the image's two channels, then 32 and
/// 64) and of a decoder's transposed ones (from 64 down to one channel).
fn test_stacks() -> (StackParams, StackParams) {
    // Each layer's weight of `shape` and bias of `bias` values, seeded from `seed`.
    let params = |layers: &[([usize; 4], usize)], seed: u64| -> StackParams {
        let seeds = (seed..).step_by(2);
        let made = layers.iter().zip(seeds);
        made.map(|(&(shape, bias), s)| (var(&shape, s), var(&[bias], s + 1)))
            .collect()
    };
    let enc = [
        ([32, 2, 4, 4], 32),
        ([32, 32, 4, 4], 32),
        ([64, 32, 4, 4], 64),
    ];
    let dec = [
        ([64, 32, 4, 4], 32),
        ([32, 32, 4, 4], 32),
        ([32, 1, 4, 4], 1),
    ];
    (params(&enc, 0), params(&dec, 20))
}

/// Between two oneDNN layers a feature map stays in oneDNN's layout ([`onednn::Link`]): the
/// stacks' outputs are the unlinked ones exactly (the same convolutions on the same values), their
/// gradients the same up to the order of the bias sums, and the maps in between were linked.
#[test]
fn linked_stacks_give_the_outputs_and_gradients_of_channel_major_ones() {
    let here = Precision::onednn_ones_here(
        "linked_stacks_give_the_outputs_and_gradients_of_channel_major_ones",
    );
    let (enc, dec) = test_stacks();
    let encoder = |x: &Tensor, link: bool, precision| {
        let layers: Vec<Conv2d> = stack_layers(&enc, precision);
        let step = |layer: &Conv2d, map: &FeatureMap, _, link| {
            layer.forward_map(map, Activation::Relu, link)
        };
        run_stack(&layers, x, link, Conv2d::takes_linked_input, step)
    };
    let decoder = |x: &Tensor, link: bool, precision| {
        let layers: Vec<ConvTranspose2d> = stack_layers(&dec, precision);
        let last = layers.len() - 1;
        let step = |layer: &ConvTranspose2d, map: &FeatureMap, i, link| {
            let act = if i < last {
                Activation::Relu
            } else {
                Activation::Sigmoid
            };
            layer.forward_map(map, (0, 0), act, link)
        };
        run_stack(&layers, x, link, ConvTranspose2d::takes_linked_input, step)
    };
    let enc_x = var(&[2, 3, 16, 16], 40);
    let dec_x = var(&[64, 3, 2, 2], 41);
    // (name, stack, input, whether the input takes a gradient, parameters, which maps the stack
    // hands on linked). Without the image's gradient (as in training) the first layer's weight
    // gradient reads its output gradient linked.
    type Case<'a> = (&'a str, Stack<'a>, &'a Var, bool, Vec<&'a Var>, Vec<bool>);
    let cases: [Case; 3] = [
        (
            "encoder",
            &encoder,
            &enc_x,
            true,
            enc.iter().flat_map(|(w, b)| [w, b]).collect(),
            vec![true, true, false],
        ),
        (
            "encoder, the image without a gradient",
            &encoder,
            &enc_x,
            false,
            enc.iter().flat_map(|(w, b)| [w, b]).collect(),
            vec![true, true, false],
        ),
        (
            "decoder",
            &decoder,
            &dec_x,
            true,
            dec.iter().flat_map(|(w, b)| [w, b]).collect(),
            vec![true, true, false],
        ),
    ];
    for ((name, stack, x, x_gradient, params, expected_links), precision) in cases
        .iter()
        .flat_map(|case| here.iter().map(move |&p| (case, p)))
    {
        let name = (name, precision);
        let run = |link: bool| {
            let input = match x_gradient {
                true => x.as_tensor().clone(),
                false => x.as_tensor().detach(),
            };
            let (y, linked) = stack(&input, link, precision);
            let x = x_gradient.then_some(*x);
            let vars = x.into_iter().chain(params.iter().copied());
            (with_gradients(y, vars), linked)
        };
        let (plain, plain_links) = run(false);
        let (linked, links) = run(true);
        assert_eq!(plain_links, vec![false; expected_links.len()], "{name:?}");
        assert_eq!(
            &links, expected_links,
            "{name:?}: which maps were handed on linked"
        );
        assert_eq!(
            linked[0].flatten_all().unwrap().to_vec1::<f32>().unwrap(),
            plain[0].flatten_all().unwrap().to_vec1::<f32>().unwrap(),
            "{name:?}: output"
        );
        for (i, (l, p)) in linked.iter().zip(&plain).enumerate().skip(1) {
            let rel = max_rel(l, p);
            assert!(rel < 1e-5, "{name:?}: gradient {i} off by {rel}");
        }
    }
}

/// While its layers train, a stack is one graph node ([`node::FusedStack`]) that hands its inner
/// maps' gradients from layer to layer instead of leaving them to candle's accumulation: its output
/// and every gradient are exactly those of the same layers run as a node each, in every precision
/// here, the maps between oneDNN layers linked in both.
#[test]
fn a_stack_as_one_node_gives_the_outputs_and_gradients_of_a_node_a_layer() {
    let mut here = vec![Precision::F32];
    here.extend(Precision::onednn_ones_here(
        "a_stack_as_one_node_gives_the_outputs_and_gradients_of_a_node_a_layer",
    ));
    let (enc, dec) = test_stacks();
    let (enc_x, dec_x) = (var(&[2, 3, 16, 16], 40), var(&[64, 3, 2, 2], 41));
    // The decoder's second layer pads its output, so that sizes are not all powers of two.
    let settings = [((0, 0), Activation::Relu), ((1, 0), Activation::Relu)];
    let settings = [settings.as_slice(), &[((0, 1), Activation::Sigmoid)]].concat();
    for precision in here {
        let convs: Vec<Conv2d> = stack_layers(&enc, precision);
        let encoder: Vec<_> = convs.iter().map(|c| (c, Activation::Relu)).collect();
        let deconvs: Vec<ConvTranspose2d> = stack_layers(&dec, precision);
        let decoder: Vec<_> = (deconvs.iter().zip(&settings))
            .map(|(d, &(padding, act))| (d, padding, act))
            .collect();
        let enc_vars = std::iter::once(&enc_x).chain(enc.iter().flat_map(|(w, b)| [w, b]));
        let dec_vars = std::iter::once(&dec_x).chain(dec.iter().flat_map(|(w, b)| [w, b]));
        let cases = [
            (
                "encoder",
                stack_node(&encoder, enc_x.as_tensor()),
                layer_nodes(&encoder, enc_x.as_tensor()),
                enc_vars.collect::<Vec<_>>(),
            ),
            (
                "decoder",
                stack_node(&decoder, dec_x.as_tensor()),
                layer_nodes(&decoder, dec_x.as_tensor()),
                dec_vars.collect(),
            ),
        ];
        for (name, stacked, per_layer, vars) in cases {
            let stacked = with_gradients(stacked.unwrap(), vars.iter().copied());
            let per_layer = with_gradients(per_layer.unwrap(), vars.iter().copied());
            assert_eq!(stacked.len(), per_layer.len());
            for (i, (s, l)) in stacked.iter().zip(&per_layer).enumerate() {
                assert_eq!(s.dims(), l.dims(), "{name} {precision}: tensor {i}");
                let values = |t: &Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
                assert_eq!(values(s), values(l), "{name} {precision}: tensor {i}");
            }
        }
    }
}
