//! `train.anchor` ([`crate::config::ModeAnchor`]): the projection that keeps the large modes of the
//! A a run started from, and the run folder's file that keeps their basis across resumes.

use super::{io_err, Error, Result};
use crate::checkpoint;
use candle_core::{Device, Tensor};
use std::collections::BTreeMap;
use std::path::Path;

/// The run folder's copy of the anchored subspace: written when the run starts, read on resume (the
/// A of a resumed run has moved, so its modes are not the ones to keep).
pub const ANCHOR_FILE: &str = "anchor.safetensors";
const FORMAT: &str = "cknet-anchor";

/// V `[L, r]` (orthonormal) and A₀ V: the anchored modes are kept while `A V = A₀ V`.
pub struct ModeAnchor {
    basis: Tensor,
    image: Tensor,
    /// ‖A₀ V‖²_F, so that the deviation is relative (1: A V = 0).
    power: f64,
}

impl ModeAnchor {
    /// The modes of `a` (`[L, L]`, as the model holds it) with |λ| ≥ `min_modulus`; refuses an A with
    /// none, naming its largest |λ|.
    pub fn of(a: &Tensor, min_modulus: f64) -> Result<Self> {
        let l = a.dim(0)?;
        let rows: Vec<f32> = a.flatten_all()?.to_vec1()?;
        let (a64, _) = crate::analysis::matrices_from_rows(&rows, &[], l, 0);
        let v = crate::analysis::invariant_basis(&a64, min_modulus)?;
        if v.ncols() == 0 {
            let radius = crate::analysis::eigenvalues(&a64, 1.0)?
                .first()
                .map_or(0.0, |e| e.magnitude);
            return Err(Error::Config(format!(
                "train.anchor.min_modulus {min_modulus}: no mode of the starting A is that large \
                 (its largest |λ| is {radius:.5}); lower it"
            )));
        }
        // nalgebra is column-major; the tensors are row-major.
        let r = v.ncols();
        let basis: Vec<f32> = v.transpose().iter().map(|&x| x as f32).collect();
        let basis = Tensor::from_vec(basis, (l, r), a.device())?;
        Self::from_basis(basis, a)
    }

    fn from_basis(basis: Tensor, a: &Tensor) -> Result<Self> {
        let image = a.detach().matmul(&basis)?;
        let power = image.sqr()?.sum_all()?.to_scalar::<f32>()? as f64;
        Ok(Self {
            basis,
            image,
            power,
        })
    }

    /// The number of anchored directions (a complex pair counts two).
    pub fn rank(&self) -> usize {
        self.basis.dim(1).unwrap_or(0)
    }

    /// `‖(A − A₀) V‖²_F / ‖A₀ V‖²_F`: how far `a` has moved the anchored modes (0: not at all).
    pub fn deviation(&self, a: &Tensor) -> Result<f32> {
        let moved = (a.matmul(&self.basis)? - &self.image)?;
        Ok((moved.sqr()?.sum_all()?.to_scalar::<f32>()? as f64 / self.power.max(1e-30)) as f32)
    }

    /// The nearest A (in Frobenius norm) with `A V = A₀ V`: `a − (a V − A₀ V) Vᵀ`. It changes `a`
    /// only along V, so `a w` stays for every w orthogonal to V.
    pub fn project(&self, a: &Tensor) -> Result<Tensor> {
        let moved = (a.matmul(&self.basis)? - &self.image)?;
        Ok((a - moved.matmul(&self.basis.t()?)?)?)
    }

    pub fn save(&self, dir: &Path) -> Result<()> {
        let path = dir.join(ANCHOR_FILE);
        let tensors = BTreeMap::from([
            ("basis".to_string(), self.basis.clone()),
            ("image".to_string(), self.image.clone()),
        ]);
        let bytes = checkpoint::encode_tensors(
            &tensors,
            FORMAT,
            &serde_json::json!({ "rank": self.rank() }),
        )?;
        crate::fsio::atomic_write(&path, &bytes).map_err(io_err(&path))
    }

    /// The anchor a run in `dir` started with.
    pub fn load(dir: &Path, device: &Device) -> Result<Self> {
        let path = dir.join(ANCHOR_FILE);
        let bytes = std::fs::read(&path).map_err(io_err(&path))?;
        let (tensors, _) = checkpoint::decode_tensors(&path, &bytes, FORMAT, device)?;
        let get = |name: &str| {
            tensors
                .get(name)
                .cloned()
                .ok_or_else(|| Error::Config(format!("{}: no tensor {name}", path.display())))
        };
        let (basis, image) = (get("basis")?, get("image")?);
        if basis.dims() != image.dims() || basis.dims().len() != 2 {
            return Err(Error::Config(format!(
                "{}: basis {:?} and image {:?} differ in shape",
                path.display(),
                basis.dims(),
                image.dims()
            )));
        }
        let power = image.sqr()?.sum_all()?.to_scalar::<f32>()? as f64;
        Ok(Self {
            basis,
            image,
            power,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A block-diagonal A: a growing rotation (|λ| 1.01) in the first two coordinates, decay after.
    fn system() -> Tensor {
        let (r, th) = (1.01f32, 0.1f32);
        let mut a = vec![0f32; 16];
        a[0] = r * th.cos();
        a[1] = -r * th.sin();
        a[4] = r * th.sin();
        a[5] = r * th.cos();
        a[10] = 0.9;
        a[15] = 0.5;
        Tensor::from_vec(a, (4, 4), &Device::Cpu).unwrap()
    }

    #[test]
    fn the_projection_keeps_the_anchored_modes_and_nothing_else() {
        let a = system();
        let anchor = ModeAnchor::of(&a, 1.0).unwrap();
        assert_eq!(anchor.rank(), 2);
        assert!(anchor.deviation(&a).unwrap() < 1e-12);
        // Changing the decaying block (columns 2 and 3) leaves the rotation's plane as it was.
        let mut other = a.to_vec2::<f32>().unwrap();
        other[2][2] = 0.99;
        other[3][2] = 0.2;
        other[0][3] = 0.4;
        let other = Tensor::new(other, &Device::Cpu).unwrap();
        assert!(anchor.deviation(&other).unwrap() < 1e-12);
        let same = (anchor.project(&other).unwrap() - &other).unwrap();
        assert!(
            max_abs(&same) < 1e-7,
            "the projection leaves such an A alone"
        );
        // Damping the rotation by s deviates by (1 − s)²; the projection undoes the damping and
        // keeps the changes to the other columns.
        let scale = Tensor::new(&[0.99f32, 0.99, 1.0, 1.0], &Device::Cpu).unwrap();
        let damped = other.broadcast_mul(&scale).unwrap();
        let d = anchor.deviation(&damped).unwrap();
        assert!((d - 1e-4).abs() < 1e-6, "{d}");
        let restored = anchor.project(&damped).unwrap();
        assert!(max_abs(&(restored - &other).unwrap()) < 1e-6);

        // Saved and loaded, it is the same anchor.
        let dir = tempfile::tempdir().unwrap();
        anchor.save(dir.path()).unwrap();
        let loaded = ModeAnchor::load(dir.path(), &Device::Cpu).unwrap();
        assert_eq!(loaded.rank(), 2);
        assert!((loaded.deviation(&damped).unwrap() - d).abs() < 1e-9);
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
    fn an_a_without_modes_that_large_is_refused_with_its_largest() {
        let err = ModeAnchor::of(&system(), 1.05).err().unwrap().to_string();
        assert!(
            err.contains("min_modulus") && err.contains("1.01000"),
            "{err}"
        );
    }
}
