//! `train.anchor` ([`crate::config::ModeAnchor`]): the projection that keeps the large modes of the
//! system a run started from (their growth and how the control drives them), and the run folder's
//! file that keeps them across resumes.

use super::{io_err, Error, Result};
use crate::checkpoint;
use candle_core::{Device, Tensor};
use std::collections::BTreeMap;
use std::path::Path;

/// The run folder's copy of the anchored modes: written when the run starts, read on resume (the
/// system of a resumed run has moved, so its modes are not the ones to keep).
pub const ANCHOR_FILE: &str = "anchor.safetensors";
const FORMAT: &str = "cknet-anchor";

/// W `[L, r]` (orthonormal, spanning the anchored modes' left eigenvectors) and `Wᵀ [A₀ B₀]`: the
/// modes' coordinates `ξ = Wᵀ z` follow `ξ' = Wᵀ A₀ z + Wᵀ B₀ u` while `Wᵀ [A B] = Wᵀ [A₀ B₀]`.
pub struct ModeAnchor {
    basis: Tensor,
    /// U `[L, L − r]`: an orthonormal basis of W's complement. In the basis [W U], A is block
    /// triangular (Wᵀ A U = 0 while Wᵀ A = M Wᵀ), so the other modes are the eigenvalues of Uᵀ A U.
    complement: Tensor,
    target: Tensor,
    /// ‖Wᵀ [A₀ B₀]‖²_F, so that the deviation is relative.
    power: f64,
}

impl ModeAnchor {
    /// The modes of `a` (`[L, L]`, as the model holds it; `b` `[L, n]`) with |λ| ≥ `min_modulus`;
    /// refuses an A with none, naming its largest |λ|.
    pub fn of(a: &Tensor, b: Option<&Tensor>, min_modulus: f64) -> Result<Self> {
        let l = a.dim(0)?;
        let rows: Vec<f32> = a.flatten_all()?.to_vec1()?;
        let (a64, _) = crate::analysis::matrices_from_rows(&rows, &[], l, 0);
        // Left eigenvectors of A are the right ones of Aᵀ.
        let w = crate::analysis::invariant_basis(&a64.transpose(), min_modulus)?;
        if w.ncols() == 0 {
            let radius = crate::analysis::eigenvalues(&a64, 1.0)?
                .first()
                .map_or(0.0, |e| e.magnitude);
            return Err(Error::Config(format!(
                "train.anchor.min_modulus {min_modulus}: no mode of the starting A is that large \
                 (its largest |λ| is {radius:.5}); lower it"
            )));
        }
        // nalgebra is column-major; the tensors are row-major.
        let basis: Vec<f32> = w.transpose().iter().map(|&x| x as f32).collect();
        let basis = Tensor::from_vec(basis, (l, w.ncols()), a.device())?;
        let target = basis.t()?.matmul(&system(a, b)?.detach())?;
        Self::new(basis, target)
    }

    /// Refuses a basis that is not orthonormal: the projection and the complement assume it (a
    /// loaded file could hold anything of the right shape).
    fn new(basis: Tensor, target: Tensor) -> Result<Self> {
        let r = basis.dim(1)?;
        let gram = basis.t()?.matmul(&basis)?;
        let eye = Tensor::eye(r, gram.dtype(), gram.device())?;
        let off = (gram - eye)?
            .abs()?
            .flatten_all()?
            .max(0)?
            .to_scalar::<f32>()?;
        if off.is_nan() || off > 1e-4 {
            return Err(Error::Config(format!(
                "the anchor's basis [{}, {r}] is not orthonormal (max |WᵀW − I| = {off:.3e})",
                basis.dim(0)?
            )));
        }
        let power = target.sqr()?.sum_all()?.to_scalar::<f32>()? as f64;
        let complement = complement(&basis)?;
        Ok(Self {
            basis,
            complement,
            target,
            power,
        })
    }

    /// `Uᵀ A U`: the block of A that holds its modes other than the anchored ones (exactly, while
    /// the anchor holds), for the growth penalty.
    pub fn free_block(&self, a: &Tensor) -> Result<Tensor> {
        Ok(self.complement.t()?.matmul(&a.matmul(&self.complement)?)?)
    }

    /// The number of anchored directions (a complex pair counts two).
    pub fn rank(&self) -> usize {
        self.basis.dim(1).unwrap_or(0)
    }

    /// `‖Wᵀ [A B] − Wᵀ [A₀ B₀]‖²_F / ‖Wᵀ [A₀ B₀]‖²_F`: how far `(a, b)` has moved the anchored
    /// modes' dynamics (0: not at all).
    pub fn deviation(&self, a: &Tensor, b: Option<&Tensor>) -> Result<f32> {
        let moved = self.moved(a, b)?;
        Ok((moved.sqr()?.sum_all()?.to_scalar::<f32>()? as f64 / self.power.max(1e-30)) as f32)
    }

    fn moved(&self, a: &Tensor, b: Option<&Tensor>) -> Result<Tensor> {
        Ok((self.basis.t()?.matmul(&system(a, b)?)? - &self.target)?)
    }

    /// The nearest `(A, B)` (in Frobenius norm) with `Wᵀ [A B] = Wᵀ [A₀ B₀]`:
    /// `[A B] − W (Wᵀ [A B] − Wᵀ [A₀ B₀])`. It changes `[A B]` only along W, so every
    /// coordinate orthogonal to the anchored modes' keeps its dynamics.
    pub fn project(&self, a: &Tensor, b: Option<&Tensor>) -> Result<(Tensor, Option<Tensor>)> {
        let projected = (system(a, b)? - self.basis.matmul(&self.moved(a, b)?)?)?;
        let l = a.dim(1)?;
        let new_b = b.map(|b| projected.narrow(1, l, b.dim(1)?)).transpose()?;
        Ok((projected.narrow(1, 0, l)?, new_b))
    }

    pub fn save(&self, dir: &Path) -> Result<()> {
        let path = dir.join(ANCHOR_FILE);
        let tensors = BTreeMap::from([
            ("basis".to_string(), self.basis.clone()),
            ("target".to_string(), self.target.clone()),
        ]);
        let payload = serde_json::json!({ "rank": self.rank() });
        let bytes = checkpoint::encode_tensors(&tensors, FORMAT, &payload)?;
        crate::fsio::atomic_write(&path, &bytes).map_err(io_err(&path))
    }

    /// The anchor a run in `dir` started with, for a model of `latent` states and `controls` inputs.
    pub fn load(dir: &Path, latent: usize, controls: usize, device: &Device) -> Result<Self> {
        let path = dir.join(ANCHOR_FILE);
        let bytes = std::fs::read(&path).map_err(io_err(&path))?;
        let (tensors, _) = checkpoint::decode_tensors(&path, &bytes, FORMAT, device)?;
        let get = |name: &str| {
            tensors
                .get(name)
                .cloned()
                .ok_or_else(|| Error::Config(format!("{}: no tensor {name}", path.display())))
        };
        let (basis, target) = (get("basis")?, get("target")?);
        let (b, t) = (basis.dims(), target.dims());
        if b.len() != 2
            || t.len() != 2
            || b[0] != latent
            || b[1] != t[0]
            || t[1] != latent + controls
        {
            return Err(Error::Config(format!(
                "{}: basis {b:?} and target {t:?} do not fit a model of L = {latent}, n = {controls} \
                 (expected [{latent}, r] and [r, {}])",
                path.display(),
                latent + controls
            )));
        }
        Self::new(basis, target).map_err(|e| match e {
            Error::Config(why) => Error::Config(format!("{}: {why}", path.display())),
            other => other,
        })
    }
}

/// An orthonormal basis `[L, L − r]` of the complement of the orthonormal columns of `basis`
/// (`[L, r]`): Gram-Schmidt over the unit vectors, each time taking the one with the largest part
/// outside the span so far (the parts' squares sum to what is left to span, so that one is never
/// small).
fn complement(basis: &Tensor) -> Result<Tensor> {
    let (l, r) = basis.dims2()?;
    let mut spanned: Vec<Vec<f64>> = basis
        .t()?
        .to_vec2::<f32>()?
        .into_iter()
        .map(|c| c.into_iter().map(f64::from).collect())
        .collect();
    let dot = |x: &[f64], y: &[f64]| x.iter().zip(y).map(|(a, b)| a * b).sum::<f64>();
    let outside = |spanned: &[Vec<f64>], i: usize| {
        let mut v = vec![0.0; l];
        v[i] = 1.0;
        // Twice, for orthogonality to working precision.
        for _ in 0..2 {
            for q in spanned {
                let c = dot(q, &v);
                v.iter_mut().zip(q).for_each(|(x, q)| *x -= c * q);
            }
        }
        v
    };
    let mut kept: Vec<Vec<f64>> = Vec::with_capacity(l - r);
    for _ in r..l {
        let v = (0..l)
            .map(|i| outside(&spanned, i))
            .max_by(|a, b| dot(a, a).total_cmp(&dot(b, b)))
            .expect("l > 0");
        let norm = dot(&v, &v).sqrt();
        let unit: Vec<f64> = v.into_iter().map(|x| x / norm).collect();
        spanned.push(unit.clone());
        kept.push(unit);
    }
    let flat: Vec<f32> = (0..l)
        .flat_map(|row| kept.iter().map(move |c| c[row] as f32))
        .collect();
    Ok(Tensor::from_vec(flat, (l, l - r), basis.device())?)
}

/// `[A B]`, `[L, L + n]`.
fn system(a: &Tensor, b: Option<&Tensor>) -> Result<Tensor> {
    Ok(match b {
        Some(b) => Tensor::cat(&[a, b], 1)?,
        None => a.clone(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A block-diagonal A: a growing rotation (|λ| 1.01) in the first two coordinates, decay after;
    /// and a B that drives all four.
    fn plant() -> (Tensor, Tensor) {
        let (r, th) = (1.01f32, 0.1f32);
        let mut a = vec![0f32; 16];
        a[0] = r * th.cos();
        a[1] = -r * th.sin();
        a[4] = r * th.sin();
        a[5] = r * th.cos();
        a[10] = 0.9;
        a[15] = 0.5;
        let b = Tensor::new(&[[1.0f32], [0.5], [0.3], [0.2]], &Device::Cpu).unwrap();
        (Tensor::from_vec(a, (4, 4), &Device::Cpu).unwrap(), b)
    }

    fn max_abs(t: &Tensor) -> f32 {
        t.abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
    }

    #[test]
    fn the_projection_keeps_the_anchored_modes_dynamics_and_nothing_else() {
        let (a, b) = plant();
        let anchor = ModeAnchor::of(&a, Some(&b), 1.0).unwrap();
        assert_eq!(anchor.rank(), 2);
        assert!(anchor.deviation(&a, Some(&b)).unwrap() < 1e-12);
        // The decaying coordinates' rows (how they evolve, and how the rotation and u drive them)
        // are free: the rotation's coordinates still evolve as they did.
        let mut other = a.to_vec2::<f32>().unwrap();
        other[2][2] = 0.99;
        other[2][0] = 0.3;
        other[3][1] = 0.2;
        let other = Tensor::new(other, &Device::Cpu).unwrap();
        let other_b = Tensor::new(&[[1.0f32], [0.5], [-0.7], [0.0]], &Device::Cpu).unwrap();
        assert!(anchor.deviation(&other, Some(&other_b)).unwrap() < 1e-12);
        let (pa, pb) = anchor.project(&other, Some(&other_b)).unwrap();
        assert!(max_abs(&(pa - &other).unwrap()) < 1e-7, "left alone");
        assert!(max_abs(&(pb.unwrap() - &other_b).unwrap()) < 1e-7);
        // Damping the rotation and weakening the control's grip on it by s deviates by (1 − s)²;
        // the projection undoes both and keeps the changes to the other rows.
        let scale = Tensor::new(&[[0.99f32], [0.99], [1.0], [1.0]], &Device::Cpu).unwrap();
        let (damped, weak) = (
            other.broadcast_mul(&scale).unwrap(),
            other_b.broadcast_mul(&scale).unwrap(),
        );
        let d = anchor.deviation(&damped, Some(&weak)).unwrap();
        assert!((d - 1e-4).abs() < 1e-6, "{d}");
        let (ra, rb) = anchor.project(&damped, Some(&weak)).unwrap();
        assert!(max_abs(&(ra - &other).unwrap()) < 1e-6);
        assert!(max_abs(&(rb.unwrap() - &other_b).unwrap()) < 1e-6);

        // Saved and loaded, it is the same anchor.
        let dir = tempfile::tempdir().unwrap();
        anchor.save(dir.path()).unwrap();
        let loaded = ModeAnchor::load(dir.path(), 4, 1, &Device::Cpu).unwrap();
        assert_eq!(loaded.rank(), 2);
        let again = loaded.deviation(&damped, Some(&weak)).unwrap();
        assert!((again - d).abs() < 1e-9);
        // A file from another model is refused, its shapes named.
        let err = ModeAnchor::load(dir.path(), 5, 1, &Device::Cpu)
            .err()
            .unwrap()
            .to_string();
        assert!(err.contains("L = 5") && err.contains("[2, 5]"), "{err}");
        // A basis of the right shape that is not orthonormal is refused too, the file named.
        let stretched = ModeAnchor {
            basis: (&loaded.basis * 2.0).unwrap(),
            complement: loaded.complement.clone(),
            target: loaded.target.clone(),
            power: loaded.power,
        };
        stretched.save(dir.path()).unwrap();
        let err = ModeAnchor::load(dir.path(), 4, 1, &Device::Cpu)
            .err()
            .unwrap()
            .to_string();
        assert!(
            err.contains("not orthonormal") && err.contains(ANCHOR_FILE),
            "{err}"
        );
    }

    #[test]
    fn the_free_block_holds_the_other_modes() {
        // A non-normal A: the block-diagonal plant mixed by a non-orthogonal S.
        let (a, b) = plant();
        let s = Tensor::new(
            &[
                [1.0f32, 0.3, -0.2, 0.1],
                [0.2, 1.0, 0.4, -0.3],
                [-0.1, 0.2, 1.0, 0.5],
                [0.3, -0.4, 0.1, 1.0],
            ],
            &Device::Cpu,
        )
        .unwrap();
        let rows = s.to_vec2::<f32>().unwrap().concat();
        let (s64, _) = crate::analysis::matrices_from_rows(&rows, &[], 4, 0);
        let inverse: Vec<f32> = s64
            .try_inverse()
            .unwrap()
            .transpose()
            .iter()
            .map(|&x| x as f32)
            .collect();
        let inverse = Tensor::from_vec(inverse, (4, 4), &Device::Cpu).unwrap();
        let mixed = s.matmul(&a).unwrap().matmul(&inverse).unwrap();
        let anchor = ModeAnchor::of(&mixed, Some(&s.matmul(&b).unwrap()), 1.0).unwrap();
        let free = anchor.free_block(&mixed).unwrap();
        assert_eq!(free.dims(), &[2, 2]);
        let u = &anchor.complement;
        let gram = u.t().unwrap().matmul(u).unwrap();
        let eye = Tensor::eye(2, candle_core::DType::F32, &Device::Cpu).unwrap();
        assert!(max_abs(&(gram - eye).unwrap()) < 1e-6, "U orthonormal");
        let across = anchor.basis.t().unwrap().matmul(u).unwrap();
        assert!(max_abs(&across) < 1e-6, "U orthogonal to W");
        let rows = free.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let (f64m, _) = crate::analysis::matrices_from_rows(&rows, &[], 2, 0);
        let mut moduli: Vec<f64> = crate::analysis::eigenvalues(&f64m, 1.0)
            .unwrap()
            .iter()
            .map(|e| e.magnitude)
            .collect();
        moduli.sort_by(f64::total_cmp);
        assert!(
            (moduli[0] - 0.5).abs() < 1e-4 && (moduli[1] - 0.9).abs() < 1e-4,
            "{moduli:?}"
        );
    }

    #[test]
    fn an_a_without_modes_that_large_is_refused_with_its_largest() {
        let (a, b) = plant();
        let err = ModeAnchor::of(&a, Some(&b), 1.05)
            .err()
            .unwrap()
            .to_string();
        assert!(
            err.contains("min_modulus") && err.contains("1.01000"),
            "{err}"
        );
    }
}
