//! oneDNN's CPU convolutions for manirep, through a thin FFI of our own.
//!
//! The library is loaded at run time (`libdnnl.so.2`, Debian's `libdnnl2`/`libdnnl-dev`,
//! the file named by `MANIREP_DNNL_LIB`, or a copy `manirep setup onednn` fetched: [`set_fallback`]), so manirep builds and runs where it is absent and
//! the caller falls back to burn's kernels. Set `MANIREP_CONV=burn` to force that fallback.
//!
//! Callers pass plain row-major buffers (NCHW activations, OIHW weights). Each primitive is
//! created once per shape with oneDNN's preferred ("any") layouts and cached; where a preferred
//! layout differs from the plain one, the call reorders into a temporary and back, which costs
//! far less than the convolution it enables (blocked layouts are what its AVX-512/AMX kernels
//! run on); the two gradient passes of a convolution share one reorder of the incoming
//! gradient ([`Library::conv2d_backward`]). Scratchpads are per call (user scratchpad mode), so
//! one primitive may run on several threads at once, as parallel evaluation does.

#[allow(clippy::all, clippy::pedantic, unsafe_op_in_unsafe_fn)]
mod ffi;

use ffi::*;
use std::collections::HashMap;
use std::ffi::c_int;
use std::path::PathBuf;
use std::ptr::{null, null_mut};
use std::sync::{Arc, Mutex, OnceLock};

/// Primitives by shape and pass; `None` where oneDNN has no implementation.
type OpCache = HashMap<(Conv2dShape, Pass), Option<Arc<Op>>>;

/// The loaded library and its CPU engine.
pub struct Library {
    api: Dnnl,
    engine: dnnl_engine_t,
    ops: Mutex<OpCache>,
}

// The engine is immutable after creation and oneDNN documents it as thread-safe.
unsafe impl Send for Library {}
unsafe impl Sync for Library {}

/// A copy of the library to load when the system has none (`manirep setup onednn` fetches
/// one into manirep's data directory); set before the first [`library`] call.
static FALLBACK: OnceLock<PathBuf> = OnceLock::new();

/// Load `path` when `libdnnl.so.2` is not on the system's library path (and
/// `MANIREP_DNNL_LIB` is unset). Only the first call counts.
pub fn set_fallback(path: PathBuf) {
    let _ = FALLBACK.set(path);
}

/// oneDNN, when it can be loaded and is not switched off by `MANIREP_CONV=burn`: the file
/// `MANIREP_DNNL_LIB` names, else the system's `libdnnl.so.2`, else the fallback copy.
pub fn library() -> Option<&'static Library> {
    static LIB: OnceLock<Option<Library>> = OnceLock::new();
    LIB.get_or_init(|| {
        if std::env::var("MANIREP_CONV").is_ok_and(|v| v == "burn") {
            return None;
        }
        let loaded = match std::env::var("MANIREP_DNNL_LIB") {
            Ok(path) => Library::load(&path),
            Err(_) => Library::load(SYSTEM).or_else(|e| match FALLBACK.get() {
                Some(f) if f.exists() => Library::load(&f.display().to_string()),
                _ => Err(e),
            }),
        };
        loaded
            .map_err(|e| {
                // Once per process: without it every convolution silently takes burn's kernels,
                // 2-3x slower, which looks like a slow machine rather than a missing package.
                eprintln!(
                    "manirep: oneDNN not loaded ({e}); convolutions use burn's slower kernels (run `manirep setup onednn`, or install libdnnl-dev; MANIREP_CONV=burn silences this)"
                );
            })
            .ok()
    })
    .as_ref()
}

/// The system library's name.
pub const SYSTEM: &str = "libdnnl.so.2";

/// The version of the library at `path` (a file or a name on the library path), loaded
/// apart from [`library`]'s: an error if it cannot be loaded or is not oneDNN 2.x.
pub fn probe(path: &str) -> Result<(i32, i32, i32), String> {
    Library::load(path).map(|l| l.version())
}

impl Library {
    /// Load the library at `path` and create its CPU engine; the FFI is oneDNN 2.x's, so
    /// another major version is refused.
    fn load(path: &str) -> Result<Self, String> {
        // SAFETY: loading runs the library's initialisers; libdnnl has no unusual ones.
        let api = unsafe { Dnnl::new(path) }.map_err(|e| format!("{path}: {e}"))?;
        // SAFETY: returns a pointer to a static struct.
        let major = unsafe { &*api.dnnl_version() }.major;
        if major != 2 {
            return Err(format!(
                "{path}: oneDNN {major}.x; manirep's bindings are oneDNN 2.x's (libdnnl.so.2)"
            ));
        }
        let mut engine = null_mut();
        // SAFETY: out-pointer to a local; index 0 is the only CPU engine.
        check(
            unsafe { api.dnnl_engine_create(&mut engine, dnnl_cpu, 0) },
            "engine",
        )?;
        Ok(Self {
            api,
            engine,
            ops: Mutex::new(HashMap::new()),
        })
    }

    /// (major, minor, patch) of the loaded library.
    pub fn version(&self) -> (i32, i32, i32) {
        // SAFETY: returns a pointer to a static struct.
        let v = unsafe { &*self.api.dnnl_version() };
        (v.major, v.minor, v.patch)
    }

    /// The widest instruction set oneDNN dispatches to: the CPU's, or lower where
    /// `ONEDNN_MAX_CPU_ISA` caps it (oneDNN's names, e.g. "avx2", "avx512_core_amx").
    pub fn effective_isa(&self) -> &'static str {
        const NAMES: [(dnnl_cpu_isa_t, &str); 10] = [
            (dnnl_cpu_isa_sse41, "sse41"),
            (dnnl_cpu_isa_avx, "avx"),
            (dnnl_cpu_isa_avx2, "avx2"),
            (dnnl_cpu_isa_avx2_vnni, "avx2_vnni"),
            (dnnl_cpu_isa_avx512_mic, "avx512_mic"),
            (dnnl_cpu_isa_avx512_mic_4ops, "avx512_mic_4ops"),
            (dnnl_cpu_isa_avx512_core, "avx512_core"),
            (dnnl_cpu_isa_avx512_core_vnni, "avx512_core_vnni"),
            (dnnl_cpu_isa_avx512_core_bf16, "avx512_core_bf16"),
            (dnnl_cpu_isa_avx512_core_amx, "avx512_core_amx"),
        ];
        // SAFETY: no arguments; reads the library's dispatch state.
        let isa = unsafe { self.api.dnnl_get_effective_cpu_isa() };
        NAMES
            .iter()
            .find(|(v, _)| *v == isa)
            .map_or("unknown", |(_, name)| name)
    }

    /// Whether bf16 convolutions run here: all three passes of a small one are implemented.
    pub fn bf16_convolutions(&'static self) -> bool {
        self.supports(&Conv2dShape {
            n: 1,
            cin: 16,
            hw: [8, 8],
            cout: 16,
            kernel: [3, 3],
            stride: [1, 1],
            padding: [1, 1],
            bias: false,
            precision: Precision::Bf16,
        })
    }

    /// Whether oneDNN implements every pass of this convolution (primitives are created and
    /// cached on the first question).
    pub fn supports(&'static self, shape: &Conv2dShape) -> bool {
        [Pass::Forward, Pass::BackwardData, Pass::BackwardWeights]
            .iter()
            .all(|&p| self.op(shape, p).is_some())
    }

    /// `y = conv(x, w) + b`; x (N, Cin, H, W), w (Cout, Cin, Kh, Kw), b (Cout) exactly when
    /// `s.bias`, y (N, Cout, Ho, Wo).
    pub fn conv2d_forward(
        &'static self,
        s: &Conv2dShape,
        x: &[f32],
        w: &[f32],
        b: Option<&[f32]>,
    ) -> Vec<f32> {
        assert_eq!(
            b.is_some(),
            s.bias,
            "{s:?}: bias given iff the shape has one"
        );
        let op = self.expect_op(s, Pass::Forward);
        let mut inputs = vec![x.as_ptr(), w.as_ptr()];
        inputs.extend(b.map(|b| b.as_ptr()));
        let mut y = Output::new(s.dst());
        self.run(&op, &inputs, &mut [y.ptr()], s);
        y.written()
    }

    /// dx (N, Cin, H, W) from dy and w.
    pub fn conv2d_backward_data(&'static self, s: &Conv2dShape, dy: &[f32], w: &[f32]) -> Vec<f32> {
        let op = self.expect_op(s, Pass::BackwardData);
        let mut dx = Output::new(s.src());
        self.run(&op, &[dy.as_ptr(), w.as_ptr()], &mut [dx.ptr()], s);
        dx.written()
    }

    /// The gradient passes of one convolution: dx when `want_dx` from dy and w, and dw (and db
    /// exactly when `s.bias`) from x and dy. dy is reordered into oneDNN's layout once for
    /// both passes where they read it in the same layout, as they usually do.
    pub fn conv2d_backward(
        &'static self,
        s: &Conv2dShape,
        x: &[f32],
        dy: &[f32],
        w: &[f32],
        want_dx: bool,
    ) -> ConvGrads {
        let mut staged = Staged::default();
        let dx = want_dx.then(|| {
            let op = self.expect_op(s, Pass::BackwardData);
            let mut dx = Output::new(s.src());
            let ins = [dy.as_ptr(), w.as_ptr()];
            self.run_staged(&op, &ins, &mut [dx.ptr()], s, &mut staged);
            dx.written()
        });
        let op = self.expect_op(s, Pass::BackwardWeights);
        let mut dw = Output::new(s.weights());
        let mut db = s.bias.then(|| Output::new([s.cout as i64, 1, 1, 1]));
        let mut outputs = vec![dw.ptr()];
        outputs.extend(db.as_mut().map(Output::ptr));
        self.run_staged(
            &op,
            &[x.as_ptr(), dy.as_ptr()],
            &mut outputs,
            s,
            &mut staged,
        );
        staged.release();
        ConvGrads {
            dx,
            dw: dw.written(),
            db: db.map(Output::written),
        }
    }

    fn expect_op(&'static self, s: &Conv2dShape, pass: Pass) -> Arc<Op> {
        self.op(s, pass).unwrap_or_else(|| {
            panic!("oneDNN has no {pass:?} primitive for {s:?}; ask supports() first")
        })
    }

    fn op(&'static self, s: &Conv2dShape, pass: Pass) -> Option<Arc<Op>> {
        let mut ops = self.ops.lock().unwrap();
        ops.entry((*s, pass))
            .or_insert_with(|| Op::create(self, s, pass).ok().map(Arc::new))
            .clone()
    }

    /// Execute `op` on user buffers: inputs first, then outputs, in the op's argument order.
    fn run(
        &'static self,
        op: &Op,
        inputs: &[*const f32],
        outputs: &mut [*mut f32],
        s: &Conv2dShape,
    ) {
        let mut staged = Staged::default();
        self.run_staged(op, inputs, outputs, s, &mut staged);
        staged.release();
    }

    /// [`Self::run`], reading inputs already in the primitive's layout from `staged` and
    /// leaving the ones it reorders there for the next primitive of the same pass.
    fn run_staged(
        &'static self,
        op: &Op,
        inputs: &[*const f32],
        outputs: &mut [*mut f32],
        s: &Conv2dShape,
        staged: &mut Staged,
    ) {
        assert_eq!(
            inputs.len() + outputs.len(),
            op.args.len(),
            "{s:?}: argument count"
        );
        let stream = STREAM.with(|st| st.get(self));
        let user: Vec<*mut f32> = inputs
            .iter()
            .map(|&p| p.cast_mut())
            .chain(outputs.iter().copied())
            .collect();
        // Per argument: the caller's buffer and, where the layouts differ, a temporary in the
        // primitive's layout (filled from the caller's buffer for inputs, unless staged).
        let mut out_temps: Vec<Vec<u8>> = Vec::new();
        let mut new_staged: Vec<(*const f32, dnnl_memory_desc_t, Vec<u8>)> = Vec::new();
        let mut mems: Vec<(Memory, Option<Memory>)> = Vec::with_capacity(op.args.len());
        for (a, &ptr) in op.args.iter().zip(&user) {
            let user_mem = Memory::new(self, &a.user, ptr.cast());
            let internal = a.reorder.as_ref().map(|reorder| {
                if !a.input {
                    out_temps.push(scratch::take(a.internal_bytes));
                    let buf = out_temps.last_mut().unwrap().as_mut_ptr();
                    return Memory::new(self, &a.internal, buf.cast());
                }
                if let Some(buf) = staged.find(self, ptr, &a.internal) {
                    return Memory::new(self, &a.internal, buf.cast());
                }
                let mut buf = scratch::take(a.internal_bytes);
                let internal = Memory::new(self, &a.internal, buf.as_mut_ptr().cast());
                reorder.execute(self, stream, &user_mem, &internal);
                new_staged.push((ptr.cast_const(), a.internal, buf));
                internal
            });
            mems.push((user_mem, internal));
        }
        let mut scratch = scratch::take(op.scratch_bytes);
        let scratch_mem = Memory::new(self, &op.scratch, scratch.as_mut_ptr().cast());
        let exec: Vec<dnnl_exec_arg_t> = op
            .args
            .iter()
            .zip(&mems)
            .map(|(a, (user, internal))| dnnl_exec_arg_t {
                arg: a.arg,
                memory: internal.as_ref().unwrap_or(user).0,
            })
            .chain([dnnl_exec_arg_t {
                arg: DNNL_ARG_SCRATCHPAD as c_int,
                memory: scratch_mem.0,
            }])
            .collect();
        // SAFETY: every memory in `exec` wraps a live buffer of its descriptor's size.
        check(
            unsafe {
                self.api
                    .dnnl_primitive_execute(op.prim, stream, exec.len() as c_int, exec.as_ptr())
            },
            "execute",
        )
        .unwrap_or_else(|e| panic!("{s:?}: {e}"));
        // Outputs computed in a blocked layout go back to the caller's plain one.
        for (a, (user, internal)) in op.args.iter().zip(&mems) {
            if let (false, Some(reorder), Some(internal)) = (a.input, &a.reorder, internal) {
                reorder.execute(self, stream, internal, user);
            }
        }
        // SAFETY: stream from this thread's cache.
        check(unsafe { self.api.dnnl_stream_wait(stream) }, "wait").unwrap();
        drop((mems, scratch_mem));
        out_temps.push(scratch);
        scratch::give_back(out_temps);
        staged.0.extend(new_staged);
    }
}

/// Inputs reordered into a primitive's layout during one pass, by the caller's buffer and the
/// layout: the next primitive that reads the same buffer in the same layout skips the reorder.
#[derive(Default)]
struct Staged(Vec<(*const f32, dnnl_memory_desc_t, Vec<u8>)>);

impl Staged {
    fn find(
        &mut self,
        lib: &Library,
        user: *mut f32,
        desc: &dnnl_memory_desc_t,
    ) -> Option<*mut u8> {
        self.0
            .iter_mut()
            .find(|(p, d, _)| {
                // SAFETY: both descriptors are initialised.
                *p == user.cast_const() && unsafe { lib.api.dnnl_memory_desc_equal(d, desc) } != 0
            })
            .map(|(_, _, buf)| buf.as_mut_ptr())
    }

    /// Hand the buffers back to this thread's pool once the pass is done.
    fn release(self) {
        scratch::give_back(self.0.into_iter().map(|(_, _, buf)| buf).collect());
    }
}

/// The gradients of [`Library::conv2d_backward`].
#[derive(Debug, PartialEq)]
pub struct ConvGrads {
    /// dx (N, Cin, H, W), when asked for.
    pub dx: Option<Vec<f32>>,
    /// dw (Cout, Cin, Kh, Kw).
    pub dw: Vec<f32>,
    /// db (Cout), exactly when the shape has a bias.
    pub db: Option<Vec<f32>>,
}

/// An output buffer that a primitive (or the reorder after it) writes whole, so it is not
/// zeroed first: a pass over every output that showed as 2-3 % of a training step.
struct Output(Vec<f32>, usize);

impl Output {
    fn new(dims: [i64; 4]) -> Self {
        let len = dims.iter().product::<i64>() as usize;
        Self(Vec::with_capacity(len), len)
    }
    fn ptr(&mut self) -> *mut f32 {
        self.0.as_mut_ptr()
    }
    /// The buffer, once the primitive that writes it has run.
    fn written(mut self) -> Vec<f32> {
        // SAFETY: capacity `len`; every primitive of this crate writes each of its outputs in
        // full (no accumulating post-ops), directly or through the reorder out of its layout.
        unsafe { self.0.set_len(self.1) };
        self.0
    }
}

mod scratch;

/// Arithmetic of a convolution.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Default)]
pub enum Precision {
    /// f32 throughout.
    #[default]
    F32,
    /// f32 tensors in and out; the kernel reads its inputs rounded to bf16 and multiplies on
    /// AMX / AVX-512-BF16 units where the CPU has them, accumulating and writing f32.
    Bf16,
}

/// A 2-D convolution (groups 1, dilation 1) with symmetric padding.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct Conv2dShape {
    /// Batch.
    pub n: usize,
    /// Input channels.
    pub cin: usize,
    /// Input rows, columns.
    pub hw: [usize; 2],
    /// Output channels.
    pub cout: usize,
    /// Kernel rows, columns.
    pub kernel: [usize; 2],
    /// Strides (rows, columns).
    pub stride: [usize; 2],
    /// Zero padding (rows, columns), both sides.
    pub padding: [usize; 2],
    /// With a bias (added in the forward pass, its gradient from the weight pass).
    pub bias: bool,
    /// Arithmetic.
    pub precision: Precision,
}

impl Conv2dShape {
    /// Output rows, columns.
    pub fn out_hw(&self) -> [usize; 2] {
        [0, 1].map(|i| (self.hw[i] + 2 * self.padding[i] - self.kernel[i]) / self.stride[i] + 1)
    }
    fn src(&self) -> [i64; 4] {
        dims([self.n, self.cin, self.hw[0], self.hw[1]])
    }
    fn weights(&self) -> [i64; 4] {
        dims([self.cout, self.cin, self.kernel[0], self.kernel[1]])
    }
    fn dst(&self) -> [i64; 4] {
        let [ho, wo] = self.out_hw();
        dims([self.n, self.cout, ho, wo])
    }
}

fn dims(d: [usize; 4]) -> [i64; 4] {
    d.map(|v| v as i64)
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
enum Pass {
    Forward,
    BackwardData,
    BackwardWeights,
}

/// One argument of a primitive: the caller's plain layout, the primitive's, and the reorder
/// between them when they differ.
struct Arg {
    arg: c_int,
    input: bool,
    user: dnnl_memory_desc_t,
    internal: dnnl_memory_desc_t,
    internal_bytes: usize,
    reorder: Option<Primitive>,
}

/// A created primitive with its arguments (inputs first, then outputs).
struct Op {
    prim: dnnl_primitive_t,
    args: Vec<Arg>,
    scratch: dnnl_memory_desc_t,
    scratch_bytes: usize,
}

// Primitives are immutable once created; oneDNN executes them concurrently with per-call
// scratchpads. They live in the library's cache for the program's lifetime, never destroyed.
unsafe impl Send for Op {}
unsafe impl Sync for Op {}

impl Op {
    fn create(lib: &'static Library, s: &Conv2dShape, pass: Pass) -> Result<Self, String> {
        let api = &lib.api;
        // bf16: the primitive reads its inputs in bf16 (reordered from the caller's f32) and
        // writes f32, so weights, activations and gradients stay f32 outside the kernel.
        let (ti, to) = match s.precision {
            Precision::F32 => (dnnl_f32, dnnl_f32),
            Precision::Bf16 => (dnnl_bf16, dnnl_f32),
        };
        let any = |d: &[i64], t: dnnl_data_type_t| md(api, d, t, dnnl_format_tag_any);
        let plain = |d: &[i64]| {
            md(
                api,
                d,
                dnnl_f32,
                if d.len() == 1 { dnnl_x } else { dnnl_nchw },
            )
        };
        let (src, wei, dst) = (s.src(), s.weights(), s.dst());
        let bias = [s.cout as i64];
        // The bias stays f32 in both precisions.
        let bias_md = if s.bias {
            Some(any(&bias, dnnl_f32)?)
        } else {
            None
        };
        let bias_ptr = bias_md
            .as_ref()
            .map_or(null(), |m| m as *const dnnl_memory_desc_t);
        let strides = [s.stride[0] as i64, s.stride[1] as i64];
        let pad = [s.padding[0] as i64, s.padding[1] as i64];
        let attr = Attr::new(api)?;
        let fwd_desc = {
            let mut d = unsafe { std::mem::zeroed::<dnnl_convolution_desc_t>() };
            // SAFETY: all descriptors are initialised locals; strides/padding have 2 entries.
            check(
                unsafe {
                    api.dnnl_convolution_forward_desc_init(
                        &mut d,
                        dnnl_forward_training,
                        dnnl_convolution_direct,
                        &any(&src, ti)?,
                        &any(&wei, ti)?,
                        bias_ptr,
                        &any(&dst, to)?,
                        strides.as_ptr(),
                        pad.as_ptr(),
                        pad.as_ptr(),
                    )
                },
                "convolution forward descriptor",
            )?;
            d
        };
        let fwd_pd = PrimitiveDesc::new(
            api,
            lib.engine,
            (&fwd_desc as *const dnnl_convolution_desc_t).cast(),
            &attr,
            null(),
        )?;
        let (desc, ins, outs) = match pass {
            Pass::Forward => {
                let mut ins = vec![
                    (DNNL_ARG_SRC, (dnnl_query_src_md, 0), &src[..]),
                    (DNNL_ARG_WEIGHTS, (dnnl_query_weights_md, 0), &wei[..]),
                ];
                if s.bias {
                    ins.push((DNNL_ARG_BIAS, (dnnl_query_weights_md, 1), &bias[..]));
                }
                (
                    fwd_desc,
                    ins,
                    vec![(DNNL_ARG_DST, (dnnl_query_dst_md, 0), &dst[..])],
                )
            }
            Pass::BackwardData => {
                let mut d = unsafe { std::mem::zeroed::<dnnl_convolution_desc_t>() };
                // SAFETY: as above.
                check(
                    unsafe {
                        api.dnnl_convolution_backward_data_desc_init(
                            &mut d,
                            dnnl_convolution_direct,
                            &any(&src, to)?,
                            &any(&wei, ti)?,
                            &any(&dst, ti)?,
                            strides.as_ptr(),
                            pad.as_ptr(),
                            pad.as_ptr(),
                        )
                    },
                    "convolution backward-data descriptor",
                )?;
                (
                    d,
                    vec![
                        (DNNL_ARG_DIFF_DST, (dnnl_query_diff_dst_md, 0), &dst[..]),
                        (DNNL_ARG_WEIGHTS, (dnnl_query_weights_md, 0), &wei[..]),
                    ],
                    vec![(DNNL_ARG_DIFF_SRC, (dnnl_query_diff_src_md, 0), &src[..])],
                )
            }
            Pass::BackwardWeights => {
                let mut d = unsafe { std::mem::zeroed::<dnnl_convolution_desc_t>() };
                // SAFETY: as above.
                check(
                    unsafe {
                        api.dnnl_convolution_backward_weights_desc_init(
                            &mut d,
                            dnnl_convolution_direct,
                            &any(&src, ti)?,
                            &any(&wei, to)?,
                            bias_ptr,
                            &any(&dst, ti)?,
                            strides.as_ptr(),
                            pad.as_ptr(),
                            pad.as_ptr(),
                        )
                    },
                    "convolution backward-weights descriptor",
                )?;
                let mut outs = vec![(
                    DNNL_ARG_DIFF_WEIGHTS,
                    (dnnl_query_diff_weights_md, 0),
                    &wei[..],
                )];
                if s.bias {
                    outs.push((
                        DNNL_ARG_DIFF_BIAS,
                        (dnnl_query_diff_weights_md, 1),
                        &bias[..],
                    ));
                }
                (
                    d,
                    vec![
                        (DNNL_ARG_SRC, (dnnl_query_src_md, 0), &src[..]),
                        (DNNL_ARG_DIFF_DST, (dnnl_query_diff_dst_md, 0), &dst[..]),
                    ],
                    outs,
                )
            }
        };
        let pd = match pass {
            Pass::Forward => fwd_pd,
            _ => PrimitiveDesc::new(
                api,
                lib.engine,
                (&desc as *const dnnl_convolution_desc_t).cast(),
                &attr,
                fwd_pd.0,
            )?,
        };
        let mut args = Vec::new();
        for (input, list) in [(true, ins), (false, outs)] {
            for (arg, (query, index), d) in list {
                let user = plain(d)?;
                // SAFETY: the pd is live; the query returns a pointer into it, copied at once.
                let internal = unsafe { *api.dnnl_primitive_desc_query_md(pd.0, query, index) };
                // SAFETY: both descriptors are initialised.
                let same = unsafe { api.dnnl_memory_desc_equal(&user, &internal) } != 0;
                let reorder = if same {
                    None
                } else if input {
                    Some(Primitive::reorder(lib, &user, &internal)?)
                } else {
                    Some(Primitive::reorder(lib, &internal, &user)?)
                };
                args.push(Arg {
                    arg: arg as c_int,
                    input,
                    user,
                    // SAFETY: initialised descriptor.
                    internal_bytes: unsafe { api.dnnl_memory_desc_get_size(&internal) },
                    internal,
                    reorder,
                });
            }
        }
        // SAFETY: as above.
        let scratch =
            unsafe { *api.dnnl_primitive_desc_query_md(pd.0, dnnl_query_scratchpad_md, 0) };
        let mut prim = null_mut();
        // SAFETY: the pd is live.
        check(
            unsafe { api.dnnl_primitive_create(&mut prim, pd.0) },
            "primitive",
        )?;
        // The primitive keeps what it needs; its descriptor can go.
        drop(pd);
        Ok(Self {
            prim,
            args,
            // SAFETY: initialised descriptor.
            scratch_bytes: unsafe { api.dnnl_memory_desc_get_size(&scratch) },
            scratch,
        })
    }
}

/// A plain or "any" descriptor (NCHW / OIHW share a tag; a bias is 1-D, `x`).
fn md(
    api: &Dnnl,
    d: &[i64],
    t: dnnl_data_type_t,
    tag: dnnl_format_tag_t,
) -> Result<dnnl_memory_desc_t, String> {
    let mut m = unsafe { std::mem::zeroed::<dnnl_memory_desc_t>() };
    // SAFETY: out-pointer to a local; `d` has `d.len()` entries.
    check(
        unsafe { api.dnnl_memory_desc_init_by_tag(&mut m, d.len() as c_int, d.as_ptr(), t, tag) },
        "memory descriptor",
    )?;
    Ok(m)
}

struct Attr<'a>(dnnl_primitive_attr_t, &'a Dnnl);

impl<'a> Attr<'a> {
    fn new(api: &'a Dnnl) -> Result<Self, String> {
        let mut a = null_mut();
        // SAFETY: out-pointer to a local.
        check(
            unsafe { api.dnnl_primitive_attr_create(&mut a) },
            "attributes",
        )?;
        let attr = Self(a, api);
        // SAFETY: live attribute.
        check(
            unsafe { api.dnnl_primitive_attr_set_scratchpad_mode(a, dnnl_scratchpad_mode_user) },
            "scratchpad mode",
        )?;
        Ok(attr)
    }
}

impl Drop for Attr<'_> {
    fn drop(&mut self) {
        // SAFETY: created by Attr::new.
        unsafe { self.1.dnnl_primitive_attr_destroy(self.0) };
    }
}

struct PrimitiveDesc<'a>(dnnl_primitive_desc_t, &'a Dnnl);

impl<'a> PrimitiveDesc<'a> {
    fn new(
        api: &'a Dnnl,
        engine: dnnl_engine_t,
        desc: const_dnnl_op_desc_t,
        attr: &Attr,
        hint: const_dnnl_primitive_desc_t,
    ) -> Result<Self, String> {
        let mut pd = null_mut();
        // SAFETY: `desc` points at an initialised operation descriptor.
        check(
            unsafe { api.dnnl_primitive_desc_create(&mut pd, desc, attr.0, engine, hint) },
            "primitive descriptor (no implementation for this shape)",
        )?;
        Ok(Self(pd, api))
    }
}

impl Drop for PrimitiveDesc<'_> {
    fn drop(&mut self) {
        // SAFETY: created by PrimitiveDesc::new.
        unsafe { self.1.dnnl_primitive_desc_destroy(self.0) };
    }
}

/// A reorder between two layouts of the same tensor (cached with its op, never destroyed).
/// Like the convolutions it takes a scratchpad per call: oneDNN's default (library) mode may
/// share one scratchpad between primitives and is not safe to execute concurrently. (The
/// joint-training tests' runs that diverged from their first step when run in parallel threads
/// were first put down to that; the cause that CI later showed was burn's process-wide random
/// generator, see `manirep_nn::backend::seeded`.)
struct Primitive {
    prim: dnnl_primitive_t,
    scratch: dnnl_memory_desc_t,
    scratch_bytes: usize,
}

unsafe impl Send for Primitive {}
unsafe impl Sync for Primitive {}

impl Primitive {
    fn reorder(
        lib: &'static Library,
        from: &dnnl_memory_desc_t,
        to: &dnnl_memory_desc_t,
    ) -> Result<Self, String> {
        let api = &lib.api;
        let attr = Attr::new(api)?;
        let mut pd = null_mut();
        // SAFETY: initialised descriptors, live engine, live attributes.
        check(
            unsafe {
                api.dnnl_reorder_primitive_desc_create(
                    &mut pd, from, lib.engine, to, lib.engine, attr.0,
                )
            },
            "reorder descriptor",
        )?;
        let pd = PrimitiveDesc(pd, api);
        // SAFETY: live pd.
        let scratch =
            unsafe { *api.dnnl_primitive_desc_query_md(pd.0, dnnl_query_scratchpad_md, 0) };
        let mut prim = null_mut();
        // SAFETY: live pd.
        check(
            unsafe { api.dnnl_primitive_create(&mut prim, pd.0) },
            "reorder",
        )?;
        Ok(Self {
            prim,
            scratch,
            // SAFETY: initialised descriptor.
            scratch_bytes: unsafe { api.dnnl_memory_desc_get_size(&scratch) },
        })
    }

    fn execute(&self, lib: &'static Library, stream: dnnl_stream_t, from: &Memory, to: &Memory) {
        let mut scratch = vec![0u8; self.scratch_bytes];
        let scratch_mem = Memory::new(lib, &self.scratch, scratch.as_mut_ptr().cast());
        let args = [
            dnnl_exec_arg_t {
                arg: DNNL_ARG_FROM as c_int,
                memory: from.0,
            },
            dnnl_exec_arg_t {
                arg: DNNL_ARG_TO as c_int,
                memory: to.0,
            },
            dnnl_exec_arg_t {
                arg: DNNL_ARG_SCRATCHPAD as c_int,
                memory: scratch_mem.0,
            },
        ];
        // SAFETY: every memory wraps a live buffer of its descriptor's size.
        check(
            unsafe {
                lib.api
                    .dnnl_primitive_execute(self.prim, stream, 3, args.as_ptr())
            },
            "reorder",
        )
        .unwrap();
        // The scratchpad is freed on return: let the reorder finish with it first.
        // SAFETY: stream from this thread's cache.
        check(unsafe { lib.api.dnnl_stream_wait(stream) }, "wait").unwrap();
    }
}

/// A memory object over a caller-owned buffer.
struct Memory(dnnl_memory_t, &'static Library);

impl Memory {
    fn new(lib: &'static Library, desc: &dnnl_memory_desc_t, ptr: *mut std::ffi::c_void) -> Self {
        let mut m = null_mut();
        // SAFETY: `ptr` outlives the memory object (both live for one `run`).
        check(
            unsafe { lib.api.dnnl_memory_create(&mut m, desc, lib.engine, ptr) },
            "memory",
        )
        .unwrap();
        Self(m, lib)
    }
}

impl Drop for Memory {
    fn drop(&mut self) {
        // SAFETY: created by Memory::new.
        unsafe { self.1.api.dnnl_memory_destroy(self.0) };
    }
}

/// One oneDNN stream per thread (streams are not shared between threads).
struct StreamCache(std::cell::Cell<dnnl_stream_t>);

impl StreamCache {
    fn get(&self, lib: &Library) -> dnnl_stream_t {
        if self.0.get().is_null() {
            let mut s = null_mut();
            // SAFETY: live engine; out-pointer to a local.
            check(
                unsafe {
                    lib.api
                        .dnnl_stream_create(&mut s, lib.engine, dnnl_stream_default_flags)
                },
                "stream",
            )
            .unwrap();
            self.0.set(s);
        }
        self.0.get()
    }
}

thread_local! {
    // Streams are never destroyed: the library outlives every thread that uses it.
    static STREAM: StreamCache = const { StreamCache(std::cell::Cell::new(null_mut())) };
}

fn check(status: dnnl_status_t, what: &str) -> Result<(), String> {
    if status == dnnl_success {
        Ok(())
    } else {
        Err(format!("oneDNN {what} failed with status {status}"))
    }
}
