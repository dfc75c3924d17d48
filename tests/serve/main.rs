//! The daemon over loopback: a random tiny checkpoint, the server in-process on 127.0.0.1:0, the
//! generated tonic client. One test binary, a file per topic; the helpers below are shared.

#[path = "../common/mod.rs"]
mod common;

mod balancing;
mod inference;
mod load;
mod observability;
mod planning;
mod refusals;

use cknet::wire;
use common::start;

use candle_core::{Device, Tensor};
use cknet::infer::Inference;
use cknet::model::Cknet;
use cknet::serve::pb;
use cknet::serve::{Limits, ServeOptions};
use std::time::Duration;
use tonic::transport::Channel;
use tonic::Code;
use tonic_types::StatusExt;

pub fn values(t: &pb::Tensor) -> Vec<f32> {
    wire::dense(t, "reply").unwrap().values
}

pub fn tensor(shape: &[usize], v: &[f32]) -> pb::Tensor {
    wire::tensor(shape, v)
}

pub fn ramp(count: usize, scale: f32) -> Vec<f32> {
    (0..count)
        .map(|i| ((i * 37 % 101) as f32 / 101.0) * scale)
        .collect()
}

pub fn assert_close(a: &[f32], b: &[f32], tol: f32) {
    assert_eq!(a.len(), b.len());
    for (i, (x, y)) in a.iter().zip(b).enumerate() {
        assert!(
            (x - y).abs() <= tol * y.abs().max(1.0),
            "element {i}: {x} vs {y}"
        );
    }
}

/// The direct (in-process, candle) answers the server must reproduce.
pub fn direct_encode(model: &Inference, n: usize, states: &[f32]) -> Vec<f32> {
    let m = &model.config.model;
    let x = Tensor::from_slice(states, (n, m.stack, m.height, m.width), &Device::Cpu).unwrap();
    let z = model
        .net
        .encode_cm(&Cknet::to_channel_major(&x).unwrap())
        .unwrap()
        .mean;
    z.flatten_all().unwrap().to_vec1().unwrap()
}

pub fn direct_decode(model: &Inference, z: &[f32]) -> Vec<f32> {
    let l = model.latent();
    let t = Tensor::from_slice(z, (z.len() / l, l), &Device::Cpu).unwrap();
    let y = model.net.decode_cm(&t).unwrap().transpose(0, 1).unwrap();
    y.flatten_all().unwrap().to_vec1().unwrap()
}

/// z_{i+1} = A z_i + B u_i in f64, from the served A and B.
pub fn manual_rollout(
    a: &[f32],
    b: &[f32],
    l: usize,
    n: usize,
    z0: &[f32],
    u: &[f32],
    h: usize,
) -> Vec<f32> {
    let mut out: Vec<f32> = z0.to_vec();
    let mut z: Vec<f64> = z0.iter().map(|&v| v as f64).collect();
    for i in 0..h {
        let next: Vec<f64> = (0..l)
            .map(|r| {
                let az: f64 = (0..l).map(|j| a[r * l + j] as f64 * z[j]).sum();
                let bu: f64 = (0..n)
                    .map(|j| b[r * n + j] as f64 * u[i * n + j] as f64)
                    .sum();
                az + bu
            })
            .collect();
        out.extend(next.iter().map(|&v| v as f32));
        z = next;
    }
    out
}
