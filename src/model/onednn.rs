//! bf16 matrix products on oneDNN's matmul primitive, which runs them on AMX-BF16 tiles (or
//! AVX512-BF16) where the CPU has them: the `bf16` precision of the convolution layers.
//!
//! oneDNN 2.x (`libdnnl.so.2`, Debian's `libdnnl2`) is loaded at run time, on first use, so the
//! binary neither links nor needs it: without it the f32 path is all there is, and asking for bf16
//! says which library is missing. Operands are rounded to bf16 (to nearest even) and products are
//! accumulated in f32 — what PyTorch's CPU autocast does. Primitives are built once per operand
//! shape and layout and kept (oneDNN's primitives may run on several threads at once); each thread
//! keeps its own stream.

use candle_core::{Error, Result};
use rayon::prelude::*;
use std::collections::HashMap;
use std::ffi::c_void;
use std::sync::{Mutex, OnceLock};

/// The library file, oneDNN 2.x's soname: the C API below is 2.x's (v3 changed the descriptors).
pub const LIBRARY: &str = "libdnnl.so.2";

// The parts of oneDNN 2.x's C API used here (oneapi/dnnl/dnnl.h, dnnl_types.h).
type Status = i32;
type Handle = *mut c_void;
const MAX_NDIMS: usize = 12;
type Dims = [i64; MAX_NDIMS];
const ENGINE_CPU: i32 = 1;
const STREAM_DEFAULT_FLAGS: u32 = 1;
const DATA_BF16: i32 = 2;
const DATA_F32: i32 = 3;
const ARG_SRC: i32 = 1;
const ARG_DST: i32 = 17;
const ARG_WEIGHTS: i32 = 33;

/// `dnnl_memory_desc_t` of oneDNN 2.x: 696 bytes, 8-aligned, filled in by the library only.
#[repr(C, align(8))]
struct MemoryDesc([u8; 696]);
/// `dnnl_matmul_desc_t` of oneDNN 2.x: 2800 bytes.
#[repr(C, align(8))]
struct MatmulDesc([u8; 2800]);

#[repr(C)]
struct ExecArg {
    arg: i32,
    memory: Handle,
}

/// The library's entry points, resolved once.
struct Api {
    engine_create: unsafe extern "C" fn(*mut Handle, i32, usize) -> Status,
    stream_create: unsafe extern "C" fn(*mut Handle, Handle, u32) -> Status,
    stream_wait: unsafe extern "C" fn(Handle) -> Status,
    memory_desc_init_by_strides:
        unsafe extern "C" fn(*mut MemoryDesc, i32, *const i64, i32, *const i64) -> Status,
    matmul_desc_init: unsafe extern "C" fn(
        *mut MatmulDesc,
        *const MemoryDesc,
        *const MemoryDesc,
        *const MemoryDesc,
        *const MemoryDesc,
    ) -> Status,
    primitive_desc_create:
        unsafe extern "C" fn(*mut Handle, *const c_void, Handle, Handle, Handle) -> Status,
    primitive_desc_destroy: unsafe extern "C" fn(Handle) -> Status,
    primitive_create: unsafe extern "C" fn(*mut Handle, Handle) -> Status,
    primitive_execute: unsafe extern "C" fn(Handle, Handle, i32, *const ExecArg) -> Status,
    memory_create:
        unsafe extern "C" fn(*mut Handle, *const MemoryDesc, Handle, *mut c_void) -> Status,
    memory_destroy: unsafe extern "C" fn(Handle) -> Status,
    /// Keeps the entry points valid.
    _library: libloading::Library,
}

/// One matmul: its primitive and its operands' descriptors.
struct Matmul {
    primitive: Handle,
    src: MemoryDesc,
    weights: MemoryDesc,
    dst: MemoryDesc,
}

/// The loaded library, its CPU engine and the primitives built so far.
struct OneDnn {
    api: Api,
    engine: Handle,
    matmuls: Mutex<HashMap<Key, &'static Matmul>>,
}

// SAFETY: oneDNN's engines and primitives may be used from any thread and concurrently (its
// documented thread-safety model); streams, which may not, are kept per thread.
unsafe impl Send for OneDnn {}
unsafe impl Sync for OneDnn {}
unsafe impl Send for Matmul {}
unsafe impl Sync for Matmul {}

/// A product's shape and its operands' (row, column) strides.
#[derive(Clone, Copy, PartialEq, Eq, Hash)]
struct Key {
    m: usize,
    n: usize,
    k: usize,
    a: (usize, usize),
    b: (usize, usize),
}

/// Primitives kept at most; a serving process that sees ever new batch sizes starts over past it.
const MAX_MATMULS: usize = 256;

fn check(status: Status, what: &str) -> Result<()> {
    match status {
        0 => Ok(()),
        s => Err(Error::msg(format!("oneDNN {what} failed (status {s})"))),
    }
}

impl OneDnn {
    fn load() -> Result<Self> {
        let missing = |e: libloading::Error| {
            Error::msg(format!(
                "bf16 precision needs oneDNN 2.x ({LIBRARY}; Debian: apt install libdnnl2): {e}"
            ))
        };
        // oneDNN runs on OpenMP, whose idle threads spin by default and then take the cores from
        // the rayon pool that does everything between the products (measured: predict with frames
        // 110 ms spinning, 79 ms passive). libgomp reads this once, when it is loaded below.
        if std::env::var_os("OMP_WAIT_POLICY").is_none() {
            std::env::set_var("OMP_WAIT_POLICY", "passive");
        }
        // SAFETY: loading runs the library's initialisers, which oneDNN keeps to itself.
        let library = unsafe { libloading::Library::new(LIBRARY) }.map_err(missing)?;
        macro_rules! entry {
            ($name:literal) => {
                // SAFETY: the symbol is oneDNN 2.x's function of the signature declared in `Api`.
                *unsafe { library.get(concat!($name, "\0").as_bytes()) }.map_err(missing)?
            };
        }
        let api = Api {
            engine_create: entry!("dnnl_engine_create"),
            stream_create: entry!("dnnl_stream_create"),
            stream_wait: entry!("dnnl_stream_wait"),
            memory_desc_init_by_strides: entry!("dnnl_memory_desc_init_by_strides"),
            matmul_desc_init: entry!("dnnl_matmul_desc_init"),
            primitive_desc_create: entry!("dnnl_primitive_desc_create"),
            primitive_desc_destroy: entry!("dnnl_primitive_desc_destroy"),
            primitive_create: entry!("dnnl_primitive_create"),
            primitive_execute: entry!("dnnl_primitive_execute"),
            memory_create: entry!("dnnl_memory_create"),
            memory_destroy: entry!("dnnl_memory_destroy"),
            _library: library,
        };
        let mut engine = std::ptr::null_mut();
        // SAFETY: a valid out-pointer; engine 0 of the CPU kind always exists.
        check(
            unsafe { (api.engine_create)(&mut engine, ENGINE_CPU, 0) },
            "engine creation",
        )?;
        Ok(Self {
            api,
            engine,
            matmuls: Mutex::new(HashMap::new()),
        })
    }

    fn desc(
        &self,
        (rows, cols): (usize, usize),
        (rs, cs): (usize, usize),
        dtype: i32,
    ) -> Result<MemoryDesc> {
        let mut dims: Dims = [0; MAX_NDIMS];
        let mut strides: Dims = [0; MAX_NDIMS];
        (dims[0], dims[1]) = (rows as i64, cols as i64);
        (strides[0], strides[1]) = (rs as i64, cs as i64);
        let mut desc = MemoryDesc([0; 696]);
        // SAFETY: `desc` is a dnnl_memory_desc_t-sized out-parameter; dims and strides have MAX_NDIMS entries.
        check(
            unsafe {
                (self.api.memory_desc_init_by_strides)(
                    &mut desc,
                    2,
                    dims.as_ptr(),
                    dtype,
                    strides.as_ptr(),
                )
            },
            "memory descriptor",
        )?;
        Ok(desc)
    }

    fn matmul(&self, key: Key) -> Result<&'static Matmul> {
        let mut cache = self.matmuls.lock().expect("not poisoned");
        if let Some(m) = cache.get(&key) {
            return Ok(m);
        }
        let src = self.desc((key.m, key.k), key.a, DATA_BF16)?;
        let weights = self.desc((key.k, key.n), key.b, DATA_BF16)?;
        let dst = self.desc((key.m, key.n), (key.n, 1), DATA_F32)?;
        let mut op = MatmulDesc([0; 2800]);
        let null = std::ptr::null();
        let (mut pd, mut primitive) = (std::ptr::null_mut(), std::ptr::null_mut());
        // SAFETY: valid descriptors and out-pointers; the primitive descriptor is destroyed once the
        // primitive (which keeps what it needs) is built.
        unsafe {
            check(
                (self.api.matmul_desc_init)(&mut op, &src, &weights, null, &dst),
                "matmul descriptor",
            )?;
            check(
                (self.api.primitive_desc_create)(
                    &mut pd,
                    (&op as *const MatmulDesc).cast(),
                    std::ptr::null_mut(),
                    self.engine,
                    std::ptr::null_mut(),
                ),
                "matmul primitive descriptor",
            )?;
            let built = (self.api.primitive_create)(&mut primitive, pd);
            (self.api.primitive_desc_destroy)(pd);
            check(built, "matmul primitive")?;
        }
        if cache.len() >= MAX_MATMULS {
            // The leaked primitives stay valid for whoever still runs one; a bounded loss.
            cache.clear();
        }
        let matmul: &'static Matmul = Box::leak(Box::new(Matmul {
            primitive,
            src,
            weights,
            dst,
        }));
        cache.insert(key, matmul);
        Ok(matmul)
    }

    /// This thread's stream.
    fn stream(&self) -> Result<Handle> {
        thread_local! {
            static STREAM: std::cell::Cell<Handle> = const { std::cell::Cell::new(std::ptr::null_mut()) };
        }
        STREAM.with(|s| {
            if s.get().is_null() {
                let mut stream = std::ptr::null_mut();
                // SAFETY: a valid out-pointer and engine.
                check(
                    unsafe {
                        (self.api.stream_create)(&mut stream, self.engine, STREAM_DEFAULT_FLAGS)
                    },
                    "stream creation",
                )?;
                s.set(stream);
            }
            Ok(s.get())
        })
    }

    /// Runs `matmul` on the three buffers.
    ///
    /// # Safety
    /// The buffers must hold what the matmul's descriptors say: `a` and `b` readable through
    /// their strides, `dst` writable for `m·n` floats.
    unsafe fn execute(
        &self,
        matmul: &Matmul,
        a: *const u16,
        b: *const u16,
        dst: *mut f32,
    ) -> Result<()> {
        let api = &self.api;
        let mut memories = [std::ptr::null_mut(); 3];
        let operands = [
            (&matmul.src, a as *mut c_void),
            (&matmul.weights, b as *mut c_void),
            (&matmul.dst, dst as *mut c_void),
        ];
        let mut status = Ok(());
        for (memory, (desc, data)) in memories.iter_mut().zip(operands) {
            status = check(
                (api.memory_create)(memory, desc, self.engine, data),
                "memory",
            );
            if status.is_err() {
                break;
            }
        }
        if status.is_ok() {
            let args = [
                ExecArg {
                    arg: ARG_SRC,
                    memory: memories[0],
                },
                ExecArg {
                    arg: ARG_WEIGHTS,
                    memory: memories[1],
                },
                ExecArg {
                    arg: ARG_DST,
                    memory: memories[2],
                },
            ];
            status = self.stream().and_then(|stream| {
                check(
                    (api.primitive_execute)(matmul.primitive, stream, 3, args.as_ptr()),
                    "matmul",
                )?;
                check((api.stream_wait)(stream), "stream wait")
            });
        }
        for memory in memories.into_iter().filter(|m| !m.is_null()) {
            (api.memory_destroy)(memory);
        }
        status
    }
}

fn library() -> Result<&'static OneDnn> {
    static LOADED: OnceLock<std::result::Result<OneDnn, String>> = OnceLock::new();
    LOADED
        .get_or_init(|| OneDnn::load().map_err(|e| e.to_string()))
        .as_ref()
        .map_err(|e| Error::msg(e.clone()))
}

/// Whether bf16 products can run here; the reason when not (the library is missing or unusable).
pub fn available() -> Result<()> {
    library().map(|_| ())
}

/// `x` rounded to bf16, to nearest even (NaN stays NaN), as bits.
pub fn to_bf16(x: &[f32]) -> Vec<u16> {
    fn round(x: f32) -> u16 {
        let bits = x.to_bits();
        if bits & 0x7fff_ffff > 0x7f80_0000 {
            return 0x7fc0;
        }
        ((bits + 0x7fff + ((bits >> 16) & 1)) >> 16) as u16
    }
    const CHUNK: usize = 1 << 15;
    let mut out = vec![0u16; x.len()];
    out.par_chunks_mut(CHUNK)
        .zip(x.par_chunks(CHUNK))
        .for_each(|(out, x)| out.iter_mut().zip(x).for_each(|(o, &v)| *o = round(v)));
    out
}

/// A bf16 matrix operand: the `[rows, cols]` matrix read from `data` through `(row, column)` strides.
#[derive(Clone, Copy)]
pub struct Bf16Matrix<'a> {
    pub data: &'a [u16],
    pub strides: (usize, usize),
}

/// `a [m, k] · b [k, n]` in f32 from bf16 operands, as a new row-major `[m, n]` matrix.
pub fn matmul(a: Bf16Matrix, b: Bf16Matrix, (m, n, k): (usize, usize, usize)) -> Result<Vec<f32>> {
    let reaches = |op: &Bf16Matrix, rows: usize, cols: usize| {
        rows == 0
            || cols == 0
            || (rows - 1) * op.strides.0 + (cols - 1) * op.strides.1 < op.data.len()
    };
    assert!(
        reaches(&a, m, k) && reaches(&b, k, n),
        "operands smaller than their shapes"
    );
    if m == 0 || n == 0 || k == 0 {
        return Ok(vec![0.0; m * n]);
    }
    let dnn = library()?;
    let matmul = dnn.matmul(Key {
        m,
        n,
        k,
        a: a.strides,
        b: b.strides,
    })?;
    let mut dst = Vec::<f32>::with_capacity(m * n);
    // SAFETY: the operands reach every element their descriptors name (checked above); dst has room
    // for the m·n floats the primitive writes, and is only read after it wrote them all.
    unsafe {
        dnn.execute(matmul, a.data.as_ptr(), b.data.as_ptr(), dst.as_mut_ptr())?;
        dst.set_len(m * n);
    }
    Ok(dst)
}
