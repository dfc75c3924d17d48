//! The `bf16` and `f32-onednn` precisions of the convolution layers: oneDNN's convolution
//! primitives (forward, backward data, backward weights). In bf16 they run on AMX-BF16 tiles (or
//! AVX512-BF16) where the CPU has them, the weight gradient in f32 where it has no AMX
//! ([`Compute::weight_gradient`]); in f32 on oneDNN's JIT kernels, which beat cknet's own
//! im2col + gemm.
//!
//! oneDNN 2.x (`libdnnl.so.2`, Debian's `libdnnl2`) is loaded at run time, on first use, so the
//! binary neither links nor needs it: without it the built-in f32 path is all there is, and asking
//! for oneDNN says which library is missing. The layers' f32 operands (channel-major images,
//! `[oc, ic, k, k]` weights) are reordered into the [`Compute`] type in the layouts the primitive
//! picks, the sums are f32 and the result is reordered back to a channel-major f32 — in bf16, what
//! PyTorch's CPU autocast does for a convolution. Where the primitive picks oneDNN's
//! channel-blocked layout (nChw16c, nChw8c), cknet's own kernels in [`super::fused`] do two of
//! those layout changes together with the layer's element-wise end: a layer's output leaves the
//! blocked layout with its bias and activation applied ([`Epilogue`]), and its output gradient
//! enters both backward passes blocked, with the activation's gradient applied
//! ([`stage_gradient`]), which halves the reorders of a bf16 training step at 32×32
//! (docs/NOTES.md, "Kernel choices"). Primitives are built once per shape (and reorders
//! once per pair of layouts) and kept: they may run on several threads at once; each thread keeps
//! its own stream and scratch memory (user-managed scratchpads: the library's own is shared by all
//! primitives).

use super::fused::{self, Activation, ChannelBlocks, Lane};
use candle_core::{Error, Result};
use half::bf16;
use std::collections::HashMap;
use std::ffi::c_void;
use std::sync::{Arc, Mutex, OnceLock};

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
const ARG_FROM: i32 = 1;
const ARG_TO: i32 = 17;
const ARG_DIFF_SRC: i32 = 129;
const ARG_DIFF_DST: i32 = 145;
const ARG_DIFF_WEIGHTS: i32 = 161;
const FORMAT_ANY: i32 = 1;
/// `dnnl_aBcd16b` (nChw16c) and `dnnl_aBcd8b` (nChw8c): the channel-blocked layouts oneDNN's
/// AVX-512 and AVX2 convolutions pick for images of a multiple of 16 or 8 channels.
const CHANNEL_BLOCKED: [(usize, i32); 2] = [(16, 69), (8, 93)];
const PROP_FORWARD_TRAINING: i32 = 64;
const CONVOLUTION_DIRECT: i32 = 1;
const QUERY_SRC_MD: i32 = 129;
const QUERY_DIFF_SRC_MD: i32 = 130;
const QUERY_WEIGHTS_MD: i32 = 131;
const QUERY_DIFF_WEIGHTS_MD: i32 = 132;
const QUERY_DST_MD: i32 = 133;
const QUERY_DIFF_DST_MD: i32 = 134;
const QUERY_SCRATCHPAD_MD: i32 = 136;
const ARG_SCRATCHPAD: i32 = 80;
/// `dnnl_scratchpad_mode_user`: each execution is handed its scratch memory (see [`Primitive`]).
const SCRATCHPAD_MODE_USER: i32 = 1;
/// `DNNL_MEMORY_ALLOCATE`: the library allocates the buffer.
const ALLOCATE: *mut c_void = usize::MAX as *mut c_void;

/// `dnnl_memory_desc_t` of oneDNN 2.x: 696 bytes, 8-aligned, filled in by the library only.
#[repr(C, align(8))]
struct MemoryDesc([u8; 696]);
/// `dnnl_convolution_desc_t` of oneDNN 2.x: 5976 bytes.
#[repr(C, align(8))]
struct ConvDesc([u8; 5976]);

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
    primitive_desc_create:
        unsafe extern "C" fn(*mut Handle, *const c_void, Handle, Handle, Handle) -> Status,
    primitive_desc_destroy: unsafe extern "C" fn(Handle) -> Status,
    primitive_destroy: unsafe extern "C" fn(Handle) -> Status,
    primitive_create: unsafe extern "C" fn(*mut Handle, Handle) -> Status,
    primitive_execute: unsafe extern "C" fn(Handle, Handle, i32, *const ExecArg) -> Status,
    memory_create:
        unsafe extern "C" fn(*mut Handle, *const MemoryDesc, Handle, *mut c_void) -> Status,
    memory_destroy: unsafe extern "C" fn(Handle) -> Status,
    memory_desc_init_by_tag:
        unsafe extern "C" fn(*mut MemoryDesc, i32, *const i64, i32, i32) -> Status,
    primitive_desc_query_md: unsafe extern "C" fn(Handle, i32, i32) -> *const MemoryDesc,
    memory_desc_get_size: unsafe extern "C" fn(*const MemoryDesc) -> usize,
    primitive_attr_create: unsafe extern "C" fn(*mut Handle) -> Status,
    primitive_attr_set_scratchpad_mode: unsafe extern "C" fn(Handle, i32) -> Status,
    reorder_primitive_desc_create: unsafe extern "C" fn(
        *mut Handle,
        *const MemoryDesc,
        Handle,
        *const MemoryDesc,
        Handle,
        Handle,
    ) -> Status,
    convolution_forward_desc_init: unsafe extern "C" fn(
        *mut ConvDesc,
        i32,
        i32,
        *const MemoryDesc,
        *const MemoryDesc,
        *const MemoryDesc,
        *const MemoryDesc,
        *const i64,
        *const i64,
        *const i64,
    ) -> Status,
    convolution_backward_data_desc_init: unsafe extern "C" fn(
        *mut ConvDesc,
        i32,
        *const MemoryDesc,
        *const MemoryDesc,
        *const MemoryDesc,
        *const i64,
        *const i64,
        *const i64,
    ) -> Status,
    convolution_backward_weights_desc_init: unsafe extern "C" fn(
        *mut ConvDesc,
        i32,
        *const MemoryDesc,
        *const MemoryDesc,
        *const MemoryDesc,
        *const MemoryDesc,
        *const i64,
        *const i64,
        *const i64,
    ) -> Status,
    /// Keeps the entry points valid.
    _library: libloading::Library,
}

/// The loaded library, its CPU engine and the primitives built so far.
struct OneDnn {
    api: Api,
    engine: Handle,
    /// Every primitive's attributes: user-managed scratchpads. With the library's (the default),
    /// Debian's build shares one scratchpad among all primitives, which then may not run on two
    /// threads at once (measured: a segfault in the daemon on an AVX2 CPU, two compute threads
    /// decoding); the daemon's compute threads do run them at once.
    attr: Handle,
    convolutions: Mutex<HashMap<ConvShape, Arc<Convolution>>>,
    /// Reorder primitives by their two descriptors' bytes.
    reorders: Mutex<HashMap<Vec<u8>, Arc<Primitive>>>,
}

// SAFETY: oneDNN's engines and primitives may be used from any thread and concurrently (its
// documented thread-safety model); streams, which may not, are kept per thread.
unsafe impl Send for OneDnn {}
unsafe impl Sync for OneDnn {}

/// Convolution shapes kept at most; a serving process that sees ever new batch sizes starts over
/// past it (a primitive still running elsewhere lives until that call drops it).
const MAX_PRIMITIVES: usize = 256;

/// oneDNN's `dnnl_unimplemented`: no implementation of the primitive on this CPU.
const UNIMPLEMENTED: Status = 3;

fn check(status: Status, what: &str) -> Result<()> {
    let reason = match status {
        0 => return Ok(()),
        1 => "out of memory",
        2 => "invalid arguments",
        UNIMPLEMENTED => "unimplemented on this CPU",
        5 => "runtime error",
        _ => "error",
    };
    Err(Error::msg(format!(
        "oneDNN {what} failed: {reason} (status {status})"
    )))
}

impl OneDnn {
    fn load() -> Result<Self> {
        let missing = |e: libloading::Error| {
            Error::msg(format!(
                "the bf16 and f32-onednn precisions need oneDNN 2.x ({LIBRARY}; Debian: apt install libdnnl2): {e}"
            ))
        };
        // oneDNN runs on OpenMP, whose idle threads spin by default and then take the cores from
        // the rayon pool that does everything between the convolutions (a predict with frames
        // took 40 % longer spinning; docs/NOTES.md, "Kernel choices"). libgomp reads this once,
        // when it is loaded below.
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
            primitive_desc_create: entry!("dnnl_primitive_desc_create"),
            primitive_desc_destroy: entry!("dnnl_primitive_desc_destroy"),
            primitive_destroy: entry!("dnnl_primitive_destroy"),
            primitive_create: entry!("dnnl_primitive_create"),
            primitive_execute: entry!("dnnl_primitive_execute"),
            memory_create: entry!("dnnl_memory_create"),
            memory_destroy: entry!("dnnl_memory_destroy"),
            memory_desc_init_by_tag: entry!("dnnl_memory_desc_init_by_tag"),
            primitive_desc_query_md: entry!("dnnl_primitive_desc_query_md"),
            memory_desc_get_size: entry!("dnnl_memory_desc_get_size"),
            primitive_attr_create: entry!("dnnl_primitive_attr_create"),
            primitive_attr_set_scratchpad_mode: entry!("dnnl_primitive_attr_set_scratchpad_mode"),
            reorder_primitive_desc_create: entry!("dnnl_reorder_primitive_desc_create"),
            convolution_forward_desc_init: entry!("dnnl_convolution_forward_desc_init"),
            convolution_backward_data_desc_init: entry!("dnnl_convolution_backward_data_desc_init"),
            convolution_backward_weights_desc_init: entry!(
                "dnnl_convolution_backward_weights_desc_init"
            ),
            _library: library,
        };
        let mut engine = std::ptr::null_mut();
        // SAFETY: a valid out-pointer; engine 0 of the CPU kind always exists.
        check(
            unsafe { (api.engine_create)(&mut engine, ENGINE_CPU, 0) },
            "engine creation",
        )?;
        let mut attr = std::ptr::null_mut();
        // SAFETY: a valid out-pointer, then the attribute just created (kept for the process).
        unsafe {
            check((api.primitive_attr_create)(&mut attr), "attribute creation")?;
            check(
                (api.primitive_attr_set_scratchpad_mode)(attr, SCRATCHPAD_MODE_USER),
                "scratchpad mode",
            )?;
        }
        Ok(Self {
            api,
            engine,
            attr,
            convolutions: Mutex::default(),
            reorders: Mutex::default(),
        })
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
}

fn library() -> Result<&'static OneDnn> {
    static LOADED: OnceLock<std::result::Result<OneDnn, String>> = OnceLock::new();
    LOADED
        .get_or_init(|| OneDnn::load().map_err(|e| e.to_string()))
        .as_ref()
        .map_err(|e| Error::msg(e.clone()))
}

/// Whether oneDNN can be loaded here; the reason when not (the library is missing or unusable).
pub fn available() -> Result<()> {
    library().map(|_| ())
}

/// Whether oneDNN's convolutions in `compute` run on this CPU (oneDNN 2.x has bf16 ones only from
/// AVX-512 on); the reason when not, the missing library included. Builds one small convolution.
pub fn supports(compute: Compute) -> Result<()> {
    let probe = ConvShape {
        n: 1,
        ic: 2,
        oc: 4,
        h: 8,
        w: 8,
        oh: 4,
        ow: 4,
        kernel: 4,
        stride: 2,
        padding: 1,
        compute,
    };
    match library()?.convolution(probe) {
        Ok(_) => Ok(()),
        Err(e) => Err(Error::msg(format!(
            "oneDNN has no {} convolutions on this CPU{}: {e}",
            compute.name(),
            match compute {
                Compute::Bf16 => " (they need AVX-512, and AVX512-BF16 or AMX to be fast; f32-onednn needs only AVX2)",
                Compute::F32 => "",
            }
        ))),
    }
}

/// A convolution's sizes: channel-major images `[ic, n, h, w]` to `[oc, n, oh, ow]`, a square kernel,
/// one stride and one left padding (the right padding follows from the sizes, so output paddings are
/// covered).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct ConvShape {
    pub n: usize,
    pub ic: usize,
    pub oc: usize,
    pub h: usize,
    pub w: usize,
    pub oh: usize,
    pub ow: usize,
    pub kernel: usize,
    pub stride: usize,
    pub padding: usize,
    pub compute: Compute,
}

/// The type of the operands inside a convolution primitive (the sums are f32 in both).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Compute {
    /// Rounded to bf16: AMX-BF16 or AVX512-BF16 where the CPU has them, emulated (slower than f32)
    /// where it has neither.
    Bf16,
    /// f32 throughout: oneDNN's JIT kernels (AVX-512, AVX2), faster than cknet's own im2col + gemm.
    F32,
}

impl Compute {
    fn name(self) -> &'static str {
        match self {
            Compute::Bf16 => "bf16",
            Compute::F32 => "f32",
        }
    }

    /// The operand type of the weight gradient's pass. oneDNN 2.6's bf16 weight-gradient kernels
    /// for AVX512-BF16 were no faster than its f32 ones at these shapes (AMD Zen 4, `cknet bench
    /// train --precision bf16`: the step 0.19-0.25 s against 0.23-0.25 s at 32x32, 0.65-0.81 s
    /// against 0.70-0.86 s at 64x64; up to 2.4x slower per pass), so bf16 takes it in f32 unless
    /// the CPU has AMX-BF16 (not measured here). An f32 weight gradient is also the exact one.
    pub fn weight_gradient(self) -> Compute {
        match self {
            Compute::Bf16 if cpu_has_amx_bf16() => Compute::Bf16,
            _ => Compute::F32,
        }
    }

    fn data_type(self) -> i32 {
        match self {
            Compute::Bf16 => DATA_BF16,
            Compute::F32 => DATA_F32,
        }
    }
}

/// AMX-BF16 (CPUID leaf 7, EDX bit 22), read once: CPUID exits to the hypervisor on a VM, and the
/// weight-gradient pass asks on every call.
fn cpu_has_amx_bf16() -> bool {
    static HAS: OnceLock<bool> = OnceLock::new();
    *HAS.get_or_init(|| {
        #[cfg(target_arch = "x86_64")]
        {
            use std::arch::x86_64::{__cpuid, __cpuid_count};
            // Leaf 7 is read only where the CPU reports it.
            __cpuid(0).eax >= 7 && __cpuid_count(7, 0).edx & (1 << 22) != 0
        }
        #[cfg(not(target_arch = "x86_64"))]
        false
    })
}

/// `dims` in the first four places of a oneDNN dimension array.
fn dims_array(dims: [usize; 4]) -> Dims {
    let mut d: Dims = [0; MAX_NDIMS];
    for (x, v) in d.iter_mut().zip(dims) {
        *x = v as i64;
    }
    d
}

/// A memory object, destroyed on drop.
struct Memory {
    handle: Handle,
    api: &'static Api,
}

impl Drop for Memory {
    fn drop(&mut self) {
        // SAFETY: the handle came from memory_create and is destroyed once.
        unsafe { (self.api.memory_destroy)(self.handle) };
    }
}

/// A primitive, destroyed when its last user drops it.
struct Primitive {
    handle: Handle,
    /// The scratch memory each execution needs and its bytes, if any ([`OneDnn::run`] hands it a
    /// thread's own).
    scratchpad: Option<(MemoryDesc, usize)>,
    api: &'static Api,
}

impl Drop for Primitive {
    fn drop(&mut self) {
        // SAFETY: the handle came from primitive_create and is destroyed once, unused.
        unsafe { (self.api.primitive_destroy)(self.handle) };
    }
}

// SAFETY: oneDNN's primitives may run on any thread and concurrently.
unsafe impl Send for Primitive {}
unsafe impl Sync for Primitive {}

/// One of a convolution's three primitives and the layouts it chose for its operands.
struct Pass {
    primitive: Primitive,
    /// The operands' descriptors in the order of the pass's arguments (see [`convolve`]).
    operands: [MemoryDesc; 3],
}

/// The three passes of one convolution shape, and the plain layouts of its operands as the layers
/// keep them: the image and the output channel-major f32, the weight `[oc, ic, k, k]` f32.
struct Convolution {
    forward: Pass,
    backward_data: Pass,
    backward_weights: Pass,
    image: MemoryDesc,
    weight: MemoryDesc,
    output: MemoryDesc,
}

impl OneDnn {
    /// A primitive from `pd`, which is destroyed here either way.
    fn primitive(&'static self, pd: Handle, what: &str) -> Result<Primitive> {
        let mut handle = std::ptr::null_mut();
        // SAFETY: a valid primitive descriptor; the primitive keeps what it needs of it, and the
        // scratchpad's descriptor is copied out while the primitive descriptor lives.
        let (built, scratchpad) = unsafe {
            let built = (self.api.primitive_create)(&mut handle, pd);
            let md = (self.api.primitive_desc_query_md)(pd, QUERY_SCRATCHPAD_MD, 0);
            let bytes = if md.is_null() {
                0
            } else {
                (self.api.memory_desc_get_size)(md)
            };
            (built, (bytes > 0).then(|| (MemoryDesc((*md).0), bytes)))
        };
        // SAFETY: created by the caller, used no more.
        unsafe { (self.api.primitive_desc_destroy)(pd) };
        check(built, what)?;
        Ok(Primitive {
            handle,
            scratchpad,
            api: &self.api,
        })
    }

    /// `[a, b, c, d]` with `strides`, or in the layout the primitive picks (`strides` None) in `dtype`.
    fn desc4(
        &self,
        dims: [usize; 4],
        strides: Option<[usize; 4]>,
        dtype: i32,
    ) -> Result<MemoryDesc> {
        let Some(strides) = strides else {
            return self.desc_by_tag(dims, dtype, FORMAT_ANY);
        };
        let (d, s) = (dims_array(dims), dims_array(strides));
        let mut desc = MemoryDesc([0; 696]);
        // SAFETY: a descriptor-sized out-parameter and MAX_NDIMS-long arrays.
        let status = unsafe {
            (self.api.memory_desc_init_by_strides)(&mut desc, 4, d.as_ptr(), dtype, s.as_ptr())
        };
        check(status, "memory descriptor")?;
        Ok(desc)
    }

    /// `[a, b, c, d]` in `dtype` in the layout of the format tag `tag`.
    fn desc_by_tag(&self, dims: [usize; 4], dtype: i32, tag: i32) -> Result<MemoryDesc> {
        let d = dims_array(dims);
        let mut desc = MemoryDesc([0; 696]);
        // SAFETY: a descriptor-sized out-parameter and a MAX_NDIMS-long array.
        let status =
            unsafe { (self.api.memory_desc_init_by_tag)(&mut desc, 4, d.as_ptr(), dtype, tag) };
        check(status, "memory descriptor")?;
        Ok(desc)
    }

    /// The primitive descriptor of `op` (a filled-in operation descriptor) and the operand layouts
    /// it chose; the caller destroys the descriptor.
    fn descriptor(
        &self,
        op: &ConvDesc,
        hint: Handle,
        queries: [i32; 3],
    ) -> Result<(Handle, [MemoryDesc; 3])> {
        let mut pd = std::ptr::null_mut();
        // SAFETY: a valid operation descriptor and out-pointer; the queried descriptors are copied
        // out while the primitive descriptor lives.
        unsafe {
            check(
                (self.api.primitive_desc_create)(
                    &mut pd,
                    (op as *const ConvDesc).cast(),
                    self.attr,
                    self.engine,
                    hint,
                ),
                "convolution primitive descriptor",
            )?;
            let operands = queries.map(|q| {
                let md = (self.api.primitive_desc_query_md)(pd, q, 0);
                MemoryDesc((*md).0)
            });
            Ok((pd, operands))
        }
    }

    /// The pass of `op` (a filled-in operation descriptor), built with `hint`.
    fn pass(&'static self, op: &ConvDesc, hint: Handle, queries: [i32; 3]) -> Result<Pass> {
        let (pd, operands) = self.descriptor(op, hint, queries)?;
        let primitive = self.primitive(pd, "convolution primitive")?;
        Ok(Pass {
            primitive,
            operands,
        })
    }

    fn convolution(&'static self, shape: ConvShape) -> Result<Arc<Convolution>> {
        let mut cache = self.convolutions.lock().expect("not poisoned");
        if let Some(c) = cache.get(&shape) {
            return Ok(c.clone());
        }
        let ConvShape {
            n,
            ic,
            oc,
            h,
            w,
            oh,
            ow,
            kernel: k,
            stride: s,
            padding: p,
            compute: _,
        } = shape;
        let right = |out: usize, size: usize| ((out - 1) * s + k).checked_sub(size + p);
        let (Some(pr_h), Some(pr_w)) = (right(oh, h), right(ow, w)) else {
            return Err(Error::msg(format!(
                "oneDNN convolution: inconsistent sizes {shape:?}"
            )));
        };
        let image = self.desc4([n, ic, h, w], Some([h * w, n * h * w, w, 1]), DATA_F32)?;
        let output = self.desc4(
            [n, oc, oh, ow],
            Some([oh * ow, n * oh * ow, ow, 1]),
            DATA_F32,
        )?;
        let weight = self.desc4([oc, ic, k, k], Some([ic * k * k, k * k, k, 1]), DATA_F32)?;
        let operand = shape.compute.data_type();
        let any_image = self.desc4([n, ic, h, w], None, operand)?;
        let any_output = self.desc4([n, oc, oh, ow], None, operand)?;
        let any_weight = self.desc4([oc, ic, k, k], None, operand)?;
        let mut strides: Dims = [0; MAX_NDIMS];
        let (mut left, mut right_pad) = ([0i64; MAX_NDIMS], [0i64; MAX_NDIMS]);
        (strides[0], strides[1]) = (s as i64, s as i64);
        (left[0], left[1]) = (p as i64, p as i64);
        (right_pad[0], right_pad[1]) = (pr_h as i64, pr_w as i64);
        let geometry = (strides.as_ptr(), left.as_ptr(), right_pad.as_ptr());
        let null = std::ptr::null();
        let api = &self.api;
        let mut op = ConvDesc([0; 5976]);
        // SAFETY: descriptors filled in by the library, MAX_NDIMS-long geometry arrays.
        unsafe {
            check(
                (api.convolution_forward_desc_init)(
                    &mut op,
                    PROP_FORWARD_TRAINING,
                    CONVOLUTION_DIRECT,
                    &any_image,
                    &any_weight,
                    null,
                    &any_output,
                    geometry.0,
                    geometry.1,
                    geometry.2,
                ),
                "convolution descriptor",
            )?;
        }
        // The forward descriptor is the backward passes' hint; its primitive is built after them.
        let (hint, forward_operands) = self.descriptor(
            &op,
            std::ptr::null_mut(),
            [QUERY_SRC_MD, QUERY_WEIGHTS_MD, QUERY_DST_MD],
        )?;
        let built = (|| {
            let mut op = ConvDesc([0; 5976]);
            // SAFETY: as above.
            unsafe {
                check(
                    (api.convolution_backward_data_desc_init)(
                        &mut op,
                        CONVOLUTION_DIRECT,
                        &any_image,
                        &any_weight,
                        &any_output,
                        geometry.0,
                        geometry.1,
                        geometry.2,
                    ),
                    "convolution backward-data descriptor",
                )?;
            }
            let backward_data = self.pass(
                &op,
                hint,
                [QUERY_DIFF_DST_MD, QUERY_WEIGHTS_MD, QUERY_DIFF_SRC_MD],
            )?;
            let mut op = ConvDesc([0; 5976]);
            // SAFETY: as above.
            unsafe {
                check(
                    (api.convolution_backward_weights_desc_init)(
                        &mut op,
                        CONVOLUTION_DIRECT,
                        &any_image,
                        &any_weight,
                        null,
                        &any_output,
                        geometry.0,
                        geometry.1,
                        geometry.2,
                    ),
                    "convolution backward-weights descriptor",
                )?;
            }
            let backward_weights = self.pass(
                &op,
                hint,
                [QUERY_SRC_MD, QUERY_DIFF_DST_MD, QUERY_DIFF_WEIGHTS_MD],
            )?;
            Ok::<_, Error>((backward_data, backward_weights))
        })();
        let forward = Pass {
            primitive: self.primitive(hint, "convolution primitive")?,
            operands: forward_operands,
        };
        let (backward_data, backward_weights) = built?;
        if cache.len() >= MAX_PRIMITIVES {
            cache.clear();
        }
        let conv = Arc::new(Convolution {
            forward,
            backward_data,
            backward_weights,
            image,
            weight,
            output,
        });
        cache.insert(shape, conv.clone());
        Ok(conv)
    }

    /// A memory object of `desc` over `data`, or over a buffer the library allocates (`data` None).
    fn memory(&'static self, desc: &MemoryDesc, data: Option<*mut c_void>) -> Result<Memory> {
        let mut handle = std::ptr::null_mut();
        // SAFETY: a valid descriptor; `data`, when given, holds what the descriptor says (callers).
        check(
            unsafe {
                (self.api.memory_create)(&mut handle, desc, self.engine, data.unwrap_or(ALLOCATE))
            },
            "memory",
        )?;
        Ok(Memory {
            handle,
            api: &self.api,
        })
    }

    /// `from` in `to_desc`'s layout and type: `from` itself when the layouts agree.
    fn reorder(
        &'static self,
        from: Memory,
        from_desc: &MemoryDesc,
        to_desc: &MemoryDesc,
    ) -> Result<Memory> {
        if from_desc.0 == to_desc.0 {
            return Ok(from);
        }
        let to = self.memory(to_desc, None)?;
        self.reorder_into(&from, from_desc, &to, to_desc)?;
        Ok(to)
    }

    /// Copies `from` into `to`, converting layout and type, with a reorder primitive built once per pair
    /// of layouts.
    fn reorder_into(
        &'static self,
        from: &Memory,
        from_desc: &MemoryDesc,
        to: &Memory,
        to_desc: &MemoryDesc,
    ) -> Result<()> {
        let key = [&from_desc.0[..], &to_desc.0[..]].concat();
        let primitive = {
            let mut cache = self.reorders.lock().expect("not poisoned");
            match cache.get(&key) {
                Some(p) => p.clone(),
                None => {
                    let mut pd = std::ptr::null_mut();
                    // SAFETY: valid descriptors and out-pointer.
                    check(
                        unsafe {
                            (self.api.reorder_primitive_desc_create)(
                                &mut pd,
                                from_desc,
                                self.engine,
                                to_desc,
                                self.engine,
                                self.attr,
                            )
                        },
                        "reorder descriptor",
                    )?;
                    let p = Arc::new(self.primitive(pd, "reorder")?);
                    if cache.len() >= 4 * MAX_PRIMITIVES {
                        cache.clear();
                    }
                    cache.insert(key, p.clone());
                    p
                }
            }
        };
        self.run(&primitive, &[(ARG_FROM, from), (ARG_TO, to)])
    }

    /// A memory object of `desc` (`bytes` long) over this thread's scratch buffer, which grows to
    /// the largest scratchpad the thread has needed: a thread runs one primitive at a time.
    fn scratch_memory(&'static self, desc: &MemoryDesc, bytes: usize) -> Result<Memory> {
        thread_local! {
            static SCRATCH: std::cell::RefCell<Vec<u64>> = const { std::cell::RefCell::new(Vec::new()) };
        }
        let data = SCRATCH.with(|b| {
            let mut b = b.borrow_mut();
            // 64-byte alignment, as oneDNN wants its buffers, from 8-byte words.
            let words = bytes.div_ceil(8) + 8;
            if b.len() < words {
                *b = vec![0; words];
            }
            let offset = b.as_ptr().align_offset(64);
            // SAFETY: offset < 8 words, so the aligned start and `bytes` after it are in the buffer.
            unsafe { b.as_mut_ptr().add(offset).cast::<c_void>() }
        });
        self.memory(desc, Some(data))
    }

    fn run(&'static self, primitive: &Primitive, args: &[(i32, &Memory)]) -> Result<()> {
        let mut args: Vec<ExecArg> = args
            .iter()
            .map(|&(arg, m)| ExecArg {
                arg,
                memory: m.handle,
            })
            .collect();
        // Dropped after the wait below, when the primitive is done with it.
        let _scratch = match &primitive.scratchpad {
            None => None,
            Some((desc, bytes)) => {
                let memory = self.scratch_memory(desc, *bytes)?;
                args.push(ExecArg {
                    arg: ARG_SCRATCHPAD,
                    memory: memory.handle,
                });
                Some(memory)
            }
        };
        let stream = self.stream()?;
        // SAFETY: the primitive and the memory objects are alive; the stream is this thread's.
        unsafe {
            check(
                (self.api.primitive_execute)(
                    primitive.handle,
                    stream,
                    args.len() as i32,
                    args.as_ptr(),
                ),
                "convolution",
            )?;
            check((self.api.stream_wait)(stream), "stream wait")
        }
    }

    /// The block of `desc`, a descriptor of `dims` in `compute`, if it is one of oneDNN's
    /// channel-blocked layouts ([`CHANNEL_BLOCKED`]), which cknet's own kernels read and write.
    fn channel_block(
        &self,
        dims: [usize; 4],
        desc: &MemoryDesc,
        compute: Compute,
    ) -> Result<Option<usize>> {
        for (block, tag) in CHANNEL_BLOCKED {
            let dtype = compute.data_type();
            if dims[1].is_multiple_of(block) && self.desc_by_tag(dims, dtype, tag)?.0 == desc.0 {
                return Ok(Some(block));
            }
        }
        Ok(None)
    }

    /// Input `i` of `pass` in the layout the pass wants: a plain slice reordered, the copy of a
    /// staged gradient made for it (any other copy reordered), or a packed weight's kept copy.
    fn input(
        &'static self,
        pass: &Pass,
        i: usize,
        input: Input,
        plain: &MemoryDesc,
    ) -> Result<Memory> {
        let wanted = &pass.operands[i];
        let (desc, data) = match input {
            Input::Packed(x, packed) => return self.packed(packed, x, plain, wanted),
            // The library only reads an input memory; the pointer is mutable in its API alone.
            Input::Plain(x) => (plain, x.as_ptr() as *mut c_void),
            Input::Staged(g) => {
                let (desc, buffer) = g
                    .copies
                    .iter()
                    .find(|(d, _)| d.0 == wanted.0)
                    .unwrap_or(&g.copies[0]);
                (desc, buffer.as_ptr())
            }
        };
        let m = self.memory(desc, Some(data))?;
        self.reorder(m, desc, wanted)
    }

    /// The copy of the weight `x` (in the plain layout `plain`) in `wanted`'s layout kept in
    /// `packed`, made now if it is the first call that wants it.
    fn packed(
        &'static self,
        packed: &PackedWeight,
        x: &[f32],
        plain: &MemoryDesc,
        wanted: &MemoryDesc,
    ) -> Result<Memory> {
        let mut copies = packed.copies.lock().expect("not poisoned");
        if let Some((desc, buffer)) = copies.iter().find(|(d, _)| d.0 == wanted.0) {
            // The buffer lives as long as `packed`, which the caller holds through the pass.
            return self.memory(desc, Some(buffer.as_mut_ptr()));
        }
        // The library only reads an input memory; the pointer is mutable in its API alone.
        let from = self.memory(plain, Some(x.as_ptr() as *mut c_void))?;
        if copies.len() >= PackedWeight::MAX_COPIES {
            return self.reorder(from, plain, wanted);
        }
        // SAFETY: a valid descriptor.
        let bytes = unsafe { (self.api.memory_desc_get_size)(wanted) };
        let buffer = Aligned::<f32>::uninit(bytes.div_ceil(4));
        let to = self.memory(wanted, Some(buffer.as_mut_ptr()))?;
        self.reorder_into(&from, plain, &to, wanted)?;
        copies.push((MemoryDesc(wanted.0), buffer));
        Ok(to)
    }

    /// Runs `pass` (operands in `compute`) on two inputs into a new f32 buffer of `out_dims` in the
    /// plain layout `plain[2]`, with `epilogue` applied to it; `plain[0]`, `plain[1]` are the plain
    /// inputs' layouts.
    fn convolve(
        &'static self,
        pass: &Pass,
        args: [i32; 3],
        inputs: [Input; 2],
        plain: [&MemoryDesc; 3],
        (out_dims, compute): ([usize; 4], Compute),
        epilogue: Option<Epilogue>,
    ) -> Result<Vec<f32>> {
        let ins = [
            self.input(pass, 0, inputs[0], plain[0])?,
            self.input(pass, 1, inputs[1], plain[1])?,
        ];
        let out_len = out_dims.iter().product();
        let run = |result: &Memory| {
            self.run(
                &pass.primitive,
                &[(args[0], &ins[0]), (args[1], &ins[1]), (args[2], result)],
            )
        };
        let blocked = match epilogue {
            Some(e) => self
                .channel_block(out_dims, &pass.operands[2], compute)?
                .map(|block| (e, block)),
            None => None,
        };
        // Out of a channel-blocked layout, cknet's kernel changes the layout and applies the
        // epilogue in one pass.
        if let Some((e, block)) = blocked {
            let [n, channels, h, w] = out_dims;
            let g = ChannelBlocks {
                n,
                channels,
                plane: h * w,
                block,
            };
            let out = &pass.operands[2];
            return match compute {
                Compute::F32 => self.run_unblocked::<f32>(out, g, e, run),
                Compute::Bf16 => self.run_unblocked::<bf16>(out, g, e, run),
            };
        }
        let mut out = Vec::<f32>::with_capacity(out_len);
        let target = self.memory(plain[2], Some(out.as_mut_ptr().cast()))?;
        if pass.operands[2].0 == plain[2].0 {
            run(&target)?;
        } else {
            let result = self.memory(&pass.operands[2], None)?;
            run(&result)?;
            drop(ins);
            self.reorder_into(&result, &pass.operands[2], &target, plain[2])?;
        }
        // SAFETY: the primitive or the reorder wrote all out_len floats of the plain layout.
        unsafe { out.set_len(out_len) };
        if let Some(e) = epilogue {
            fused::bias_act_in_place(&mut out, e.bias, e.act);
        }
        Ok(out)
    }

    /// `run` (a primitive whose result is `desc`, `g`'s map blocked in `L`s) into a new aligned
    /// buffer, then the epilogue `e` out of it into a channel-major f32 map.
    fn run_unblocked<L: Lane>(
        &'static self,
        desc: &MemoryDesc,
        g: ChannelBlocks,
        e: Epilogue,
        run: impl FnOnce(&Memory) -> Result<()>,
    ) -> Result<Vec<f32>> {
        let raw = Aligned::<L>::uninit(g.n * g.channels * g.plane);
        run(&self.memory(desc, Some(raw.as_mut_ptr()))?)?;
        // SAFETY: the primitive wrote its whole result, all of `raw` (the caller's `desc`).
        let raw = unsafe { raw.assume_init() };
        Ok(fused::bias_act_unblocked(raw, g, e.bias, e.act))
    }
}

/// `act(· + bias)`, applied to a pass's output as it leaves oneDNN's layout.
#[derive(Clone, Copy)]
pub struct Epilogue<'a> {
    pub bias: &'a [f32],
    pub act: Activation,
}

/// An operand of a pass: a channel-major (or, for weights, `[oc, ic, k, k]`) f32 slice, or a layer
/// gradient staged by [`stage_gradient`].
#[derive(Clone, Copy)]
pub enum Input<'a> {
    Plain(&'a [f32]),
    Staged(&'a StagedGradient),
    /// A weight `[oc, ic, k, k]` that does not change, with the copies of it made so far.
    Packed(&'a [f32], &'a PackedWeight),
}

/// Copies of a weight that no longer changes (a model that serves or is evaluated, not one that
/// trains) in each layout and type its passes have asked for, made on first use and kept, so that
/// a call reorders none (otherwise a 120-frame predict reorders each weight once per decoded chunk;
/// `ONEDNN_VERBOSE=1` shows them).
#[derive(Default)]
pub struct PackedWeight {
    /// At most [`PackedWeight::MAX_COPIES`], never removed: a pass may be reading one. The
    /// buffers hold any operand type's bytes (f32 words, bf16 ones too); oneDNN alone reads them.
    copies: Mutex<Vec<(MemoryDesc, Aligned<f32>)>>,
}

impl PackedWeight {
    /// Layouts kept per weight (a layer's passes ask for one or two); past it a call reorders.
    const MAX_COPIES: usize = 8;

    /// How many layouts are kept (for tests).
    pub fn copies(&self) -> usize {
        self.copies.lock().expect("not poisoned").len()
    }
}

impl std::fmt::Debug for PackedWeight {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        // try_lock: a Debug print must not wait for (or deadlock with) a pass making a copy.
        match self.copies.try_lock() {
            Ok(copies) => write!(f, "PackedWeight({} copies)", copies.len()),
            Err(_) => f.write_str("PackedWeight(busy)"),
        }
    }
}

/// `len` `L`s from a 64-byte boundary, where oneDNN puts the buffers it allocates itself: its
/// kernels load and store whole cache lines, and on the 16-byte boundary of `Vec`'s allocations
/// every one of them straddled two, and a bf16 step's convolutions took 1.7 times as long
/// (docs/NOTES.md, "Kernel choices").
struct Aligned<L> {
    ptr: std::ptr::NonNull<L>,
    len: usize,
}

// SAFETY: an owned buffer of plain values, like a Vec.
unsafe impl<L: Send> Send for Aligned<L> {}
unsafe impl<L: Sync> Sync for Aligned<L> {}

impl<L> Aligned<L> {
    /// The allocation of `len` `L`s (at least one byte).
    fn layout(len: usize) -> std::alloc::Layout {
        std::alloc::Layout::from_size_align(len.max(1) * std::mem::size_of::<L>(), 64)
            .expect("a buffer's size")
    }
}

impl<L: Lane> Aligned<L> {
    /// A buffer whose elements are not yet written.
    fn uninit(len: usize) -> Self {
        let layout = Self::layout(len);
        // SAFETY: a layout of non-zero size.
        let raw = unsafe { std::alloc::alloc(layout) };
        let ptr = std::ptr::NonNull::new(raw.cast())
            .unwrap_or_else(|| std::alloc::handle_alloc_error(layout));
        Self { ptr, len }
    }

    fn uninit_mut(&mut self) -> &mut [std::mem::MaybeUninit<L>] {
        // SAFETY: `len` elements allocated; MaybeUninit needs no initialisation.
        unsafe { std::slice::from_raw_parts_mut(self.ptr.as_ptr().cast(), self.len) }
    }

    /// The elements.
    ///
    /// # Safety
    /// Every element has been written (through [`Aligned::uninit_mut`] or by oneDNN).
    unsafe fn assume_init(&self) -> &[L] {
        // SAFETY: allocated and, by the caller, written.
        unsafe { std::slice::from_raw_parts(self.ptr.as_ptr(), self.len) }
    }

    fn as_mut_ptr(&self) -> *mut c_void {
        self.ptr.as_ptr().cast()
    }
}

impl<L> Drop for Aligned<L> {
    fn drop(&mut self) {
        // SAFETY: allocated in `uninit` with this layout, freed once.
        unsafe { std::alloc::dealloc(self.ptr.as_ptr().cast(), Self::layout(self.len)) };
    }
}

/// A buffer in one of oneDNN's layouts, in the operand type of its pass; every element written.
enum Buffer {
    F32(Aligned<f32>),
    Bf16(Aligned<bf16>),
}

impl Buffer {
    /// The start, mutable in oneDNN's API only (the passes only read their inputs).
    fn as_ptr(&self) -> *mut c_void {
        match self {
            Buffer::F32(v) => v.as_mut_ptr(),
            Buffer::Bf16(v) => v.as_mut_ptr(),
        }
    }
}

/// A layer's gradient before its activation, `grad ⊙ act'(y)`, written once, straight from the
/// channel-major `grad` and `y`, in the layouts and types of the two passes that read it; and its
/// per-channel sums, the bias gradient. Made channel-major and then reordered into each pass's
/// layout, it was written three times and read three times.
pub struct StagedGradient {
    copies: Vec<(MemoryDesc, Buffer)>,
    pub bias: Vec<f32>,
}

/// Where a layer's output gradient enters its oneDNN convolution: as the convolution's output (a
/// convolution layer, whose backward passes are backward data and backward weights) or as its
/// image (a transposed convolution, whose backward passes are the forward pass and backward
/// weights).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Role {
    Output,
    Image,
}

/// `grad ⊙ act'(y)` staged for `shape`'s two backward passes of a layer in `role`, or `None` where
/// either pass wants a layout other than oneDNN's channel-blocked ones (the caller then takes the
/// channel-major path).
pub fn stage_gradient(
    shape: ConvShape,
    role: Role,
    grad: &[f32],
    y: &[f32],
    act: Activation,
) -> Result<Option<StagedGradient>> {
    let dnn = library()?;
    let weights = ConvShape {
        compute: shape.compute.weight_gradient(),
        ..shape
    };
    let (c, cw) = (dnn.convolution(shape)?, dnn.convolution(weights)?);
    let ConvShape { n, ic, oc, .. } = shape;
    let (dims, first, second) = match role {
        Role::Output => (
            [n, oc, shape.oh, shape.ow],
            &c.backward_data.operands[0],
            &cw.backward_weights.operands[1],
        ),
        Role::Image => (
            [n, ic, shape.h, shape.w],
            &c.forward.operands[0],
            &cw.backward_weights.operands[0],
        ),
    };
    let blocks = (
        dnn.channel_block(dims, first, shape.compute)?,
        dnn.channel_block(dims, second, weights.compute)?,
    );
    let (Some(block), Some(second_block)) = blocks else {
        return Ok(None);
    };
    if block != second_block {
        return Ok(None);
    }
    let g = ChannelBlocks {
        n,
        channels: dims[1],
        plane: dims[2] * dims[3],
        block,
    };
    let one = first.0 == second.0;
    let (copies, bias) = match (shape.compute, weights.compute, one) {
        (Compute::F32, _, true) => {
            let (a, _, bias) = stage::<f32, f32>(grad, y, g, act, false);
            (vec![(MemoryDesc(first.0), Buffer::F32(a))], bias)
        }
        (Compute::Bf16, _, true) => {
            let (a, _, bias) = stage::<bf16, f32>(grad, y, g, act, false);
            (vec![(MemoryDesc(first.0), Buffer::Bf16(a))], bias)
        }
        (Compute::Bf16, Compute::F32, false) => {
            let (a, b, bias) = stage::<bf16, f32>(grad, y, g, act, true);
            (
                vec![
                    (MemoryDesc(first.0), Buffer::Bf16(a)),
                    (MemoryDesc(second.0), Buffer::F32(b)),
                ],
                bias,
            )
        }
        // Two layouts of one type: not a combination oneDNN has chosen here.
        _ => return Ok(None),
    };
    Ok(Some(StagedGradient { copies, bias }))
}

/// [`fused::act_backward_blocked`] into new buffers: one of `A`s, and one of `B`s if `both` (of
/// no elements if not); the kernel writes every element of both.
fn stage<A: Lane, B: Lane>(
    grad: &[f32],
    y: &[f32],
    g: ChannelBlocks,
    act: Activation,
    both: bool,
) -> (Aligned<A>, Aligned<B>, Vec<f32>) {
    let len = grad.len();
    let mut a = Aligned::<A>::uninit(len);
    let mut b = Aligned::<B>::uninit(if both { len } else { 0 });
    let b_out = both.then(|| b.uninit_mut());
    let bias = fused::act_backward_blocked(grad, y, g, act, a.uninit_mut(), b_out);
    (a, b, bias)
}

/// Which of a convolution's passes to run.
#[derive(Clone, Copy)]
enum Which {
    Forward,
    BackwardData,
    BackwardWeights,
}

/// Runs pass `which` of `shape`'s convolution on its two inputs, with `epilogue` applied to its
/// output.
fn convolve(
    shape: ConvShape,
    which: Which,
    inputs: [Input; 2],
    epilogue: Option<Epilogue>,
) -> Result<Vec<f32>> {
    let ConvShape { n, ic, oc, .. } = shape;
    let image = [n, ic, shape.h, shape.w];
    let output = [n, oc, shape.oh, shape.ow];
    let weight = [oc, ic, shape.kernel, shape.kernel];
    let dnn = library()?;
    let c = dnn.convolution(shape)?;
    // Per pass: the primitive, its arguments, and the plain layouts and sizes of its operands.
    let (pass, args, plain, dims) = match which {
        Which::Forward => (
            &c.forward,
            [ARG_SRC, ARG_WEIGHTS, ARG_DST],
            [&c.image, &c.weight, &c.output],
            [image, weight, output],
        ),
        Which::BackwardData => (
            &c.backward_data,
            [ARG_DIFF_DST, ARG_WEIGHTS, ARG_DIFF_SRC],
            [&c.output, &c.weight, &c.image],
            [output, weight, image],
        ),
        Which::BackwardWeights => (
            &c.backward_weights,
            [ARG_SRC, ARG_DIFF_DST, ARG_DIFF_WEIGHTS],
            [&c.image, &c.output, &c.weight],
            [image, output, weight],
        ),
    };
    for (input, dims) in inputs.iter().zip(dims) {
        if let Input::Plain(x) | Input::Packed(x, _) = input {
            assert!(
                x.len() == dims.iter().product::<usize>(),
                "operands of other sizes than {shape:?}"
            );
        }
    }
    dnn.convolve(
        pass,
        args,
        inputs,
        plain,
        (dims[2], shape.compute),
        epilogue,
    )
}

/// The convolution `y [oc, n, oh, ow] = conv(x [ic, n, h, w], weight [oc, ic, k, k])`, then
/// `epilogue`, in `shape.compute` with f32 sums; all three f32, channel-major.
pub fn conv_forward(
    shape: ConvShape,
    x: Input,
    weight: Input,
    epilogue: Option<Epilogue>,
) -> Result<Vec<f32>> {
    convolve(shape, Which::Forward, [x, weight], epilogue)
}

/// The gradient of the image from the output's: the adjoint of [`conv_forward`] in x (a transposed
/// convolution), `[oc, n, oh, ow]` to `[ic, n, h, w]`, then `epilogue`.
pub fn conv_backward_data(
    shape: ConvShape,
    gy: Input,
    weight: Input,
    epilogue: Option<Epilogue>,
) -> Result<Vec<f32>> {
    convolve(shape, Which::BackwardData, [gy, weight], epilogue)
}

/// The gradient of the weight `[oc, ic, k, k]` from the image and the output's gradient, in
/// [`Compute::weight_gradient`] of `shape.compute`.
pub fn conv_backward_weights(shape: ConvShape, x: Input, gy: Input) -> Result<Vec<f32>> {
    let compute = shape.compute.weight_gradient();
    convolve(
        ConvShape { compute, ..shape },
        Which::BackwardWeights,
        [x, gy],
        None,
    )
}
