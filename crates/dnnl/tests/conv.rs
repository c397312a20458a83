//! oneDNN's three convolution passes against a direct loop implementation.

use manirep_dnnl::{Conv2dShape, Precision, library};

fn naive_forward(s: &Conv2dShape, x: &[f32], w: &[f32]) -> Vec<f32> {
    let [h, wd] = s.hw;
    let [ho, wo] = s.out_hw();
    let [kh, kw] = s.kernel;
    let mut y = vec![0.0; s.n * s.cout * ho * wo];
    for n in 0..s.n {
        for o in 0..s.cout {
            for i in 0..ho {
                for j in 0..wo {
                    let mut acc = 0.0f64;
                    for c in 0..s.cin {
                        for a in 0..kh {
                            for b in 0..kw {
                                let yy = (i * s.stride[0] + a) as isize - s.padding[0] as isize;
                                let xx = (j * s.stride[1] + b) as isize - s.padding[1] as isize;
                                if yy < 0 || xx < 0 || yy >= h as isize || xx >= wd as isize {
                                    continue;
                                }
                                let xv = x[((n * s.cin + c) * h + yy as usize) * wd + xx as usize];
                                let wv = w[((o * s.cin + c) * kh + a) * kw + b];
                                acc += (xv * wv) as f64;
                            }
                        }
                    }
                    y[((n * s.cout + o) * ho + i) * wo + j] = acc as f32;
                }
            }
        }
    }
    y
}

fn values(n: usize, seed: u32) -> Vec<f32> {
    let mut state = seed.wrapping_mul(2_654_435_761).max(1);
    (0..n)
        .map(|_| {
            state ^= state << 13;
            state ^= state >> 17;
            state ^= state << 5;
            (state as f32 / u32::MAX as f32) * 2.0 - 1.0
        })
        .collect()
}

fn dot(a: &[f32], b: &[f32]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (*x as f64) * (*y as f64))
        .sum()
}

#[test]
fn three_passes_match_direct_convolution() {
    // CI installs Debian's libdnnl-dev (README); without it there is nothing to test.
    let lib = library().expect("libdnnl.so.2 not found: apt-get install libdnnl-dev");
    assert_eq!(
        lib.version().0,
        2,
        "oneDNN {:?}: the FFI is for 2.x",
        lib.version()
    );
    for s in [
        Conv2dShape {
            n: 2,
            cin: 3,
            hw: [13, 10],
            cout: 5,
            kernel: [3, 3],
            stride: [1, 1],
            padding: [1, 1],
            precision: Precision::F32,
            bias: false,
        },
        Conv2dShape {
            n: 1,
            cin: 4,
            hw: [15, 12],
            cout: 16,
            kernel: [7, 7],
            stride: [2, 2],
            padding: [3, 3],
            precision: Precision::F32,
            bias: true,
        },
        Conv2dShape {
            n: 3,
            cin: 32,
            hw: [6, 7],
            cout: 16,
            kernel: [1, 1],
            stride: [2, 2],
            padding: [0, 0],
            precision: Precision::F32,
            bias: false,
        },
    ] {
        assert!(lib.supports(&s), "{s:?}");
        let [ho, wo] = s.out_hw();
        let x = values(s.n * s.cin * s.hw[0] * s.hw[1], 1);
        let w = values(s.cout * s.cin * s.kernel[0] * s.kernel[1], 2);
        let bias = s.bias.then(|| values(s.cout, 4));
        let y = lib.conv2d_forward(&s, &x, &w, bias.as_deref());
        assert_eq!(y.len(), s.n * s.cout * ho * wo, "{s:?}: output length");
        let want = naive_forward(&s, &x, &w);
        let plane = ho * wo;
        for (i, (a, b)) in y.iter().zip(&want).enumerate() {
            let b = b + bias.as_ref().map_or(0.0, |v| v[(i / plane) % s.cout]);
            assert!((a - b).abs() < 1e-4, "{s:?}: {a} vs {b}");
        }
        // Adjoint identities: <dy, conv(x, w)> = <conv_x^T(dy), x> = <conv_w^T(dy), w>.
        let dy = values(y.len(), 3);
        let dx = lib.conv2d_backward_data(&s, &dy, &w);
        let weights = lib.conv2d_backward(&s, &x, &dy, &w, false);
        assert_eq!(weights.dx, None, "{s:?}: dx not asked for");
        assert_eq!(weights.db.is_some(), s.bias, "{s:?}: db iff bias");
        let (dw, db) = (weights.dw, weights.db);
        assert_eq!(
            (dx.len(), dw.len()),
            (x.len(), w.len()),
            "{s:?}: gradient lengths"
        );
        if let Some(db) = &db {
            // d<dy, y>/db_c = sum of dy over channel c.
            for (c, &g) in db.iter().enumerate() {
                let want: f32 = (0..s.n)
                    .flat_map(|n| dy[(n * s.cout + c) * plane..(n * s.cout + c + 1) * plane].iter())
                    .sum();
                assert!(
                    (g - want).abs() < 1e-3 * (1.0 + want.abs()),
                    "{s:?} db[{c}]: {g} vs {want}"
                );
            }
        }
        // Both passes in one call (dy reordered once) give the same numbers as one at a time.
        let joint = lib.conv2d_backward(&s, &x, &dy, &w, true);
        assert_eq!(
            (joint.dx.as_ref(), &joint.dw, &joint.db),
            (Some(&dx), &dw, &db),
            "{s:?}: joint backward"
        );
        let lhs = dot(&dy, &want);
        assert!(
            (dot(&dx, &x) - lhs).abs() < 1e-3 * lhs.abs().max(1.0),
            "{s:?} dx"
        );
        assert!(
            (dot(&dw, &w) - lhs).abs() < 1e-3 * lhs.abs().max(1.0),
            "{s:?} dw"
        );
    }
}

/// Whether the CPU has what oneDNN 2.6's `avx512_core` kernels need.
fn cpu_has_avx512_core() -> bool {
    is_x86_feature_detected!("avx512f")
        && is_x86_feature_detected!("avx512bw")
        && is_x86_feature_detected!("avx512dq")
        && is_x86_feature_detected!("avx512vl")
}

/// The cap oneDNN reads, upper-cased, if set.
fn isa_cap() -> Option<String> {
    ["ONEDNN_MAX_CPU_ISA", "DNNL_MAX_CPU_ISA"]
        .iter()
        .find_map(|v| std::env::var(v).ok().filter(|v| !v.trim().is_empty()))
        .map(|v| v.trim().to_ascii_uppercase())
}

#[test]
fn effective_isa_follows_the_cpu_and_the_cap() {
    let lib = library().expect("libdnnl.so.2 not found: apt-get install libdnnl-dev");
    let isa = lib.effective_isa();
    let avx2 = is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma");
    // The prefix of oneDNN's name for the widest ISA it may use here.
    let uncapped = if cpu_has_avx512_core() {
        "avx512_core"
    } else if avx2 {
        "avx2"
    } else {
        "" // older CPUs: not asserted
    };
    let want = match isa_cap().as_deref() {
        None | Some("ALL") => uncapped,
        Some("SSE41") => "sse41",
        Some("AVX2") if avx2 => "avx2",
        Some(cap) if cap.starts_with("AVX512_CORE") => uncapped,
        Some(_) => "",
    };
    assert!(
        isa.starts_with(want),
        "cap {:?}: oneDNN runs at {isa}",
        isa_cap()
    );
}

/// bf16 convolutions exist exactly where oneDNN runs its `avx512_core` kernels or above; there
/// their three passes stay within bf16 rounding, elsewhere no pass is offered (and the
/// callers refuse `bf16`, crates/nn/tests/cpu.rs).
#[test]
fn bf16_passes_stay_within_bf16_rounding_where_the_cpu_has_them() {
    let lib = library().expect("libdnnl.so.2 not found: apt-get install libdnnl-dev");
    let s = Conv2dShape {
        n: 2,
        cin: 16,
        hw: [9, 7],
        cout: 8,
        kernel: [3, 3],
        stride: [1, 1],
        padding: [1, 1],
        precision: Precision::Bf16,
        bias: false,
    };
    let isa = lib.effective_isa();
    let expected = isa.starts_with("avx512_core");
    assert_eq!(lib.bf16_convolutions(), expected, "oneDNN at {isa}");
    assert_eq!(lib.supports(&s), expected, "oneDNN at {isa}: {s:?}");
    if !expected {
        eprintln!("oneDNN at {isa}: no bf16 convolutions, as expected; numerics not run");
        return;
    }
    let [ho, wo] = s.out_hw();
    let x = values(s.n * s.cin * s.hw[0] * s.hw[1], 5);
    let w = values(s.cout * s.cin * 9, 6);
    let y = lib.conv2d_forward(&s, &x, &w, None);
    assert_eq!(y.len(), s.n * s.cout * ho * wo);
    let want = naive_forward(&s, &x, &w);
    // 144 products of values in [-1, 1], each input rounded to 8 mantissa bits.
    let (mut worst, mut exact) = (0.0f32, true);
    for (a, b) in y.iter().zip(&want) {
        worst = worst.max((a - b).abs());
        exact &= a == b;
    }
    assert!(worst < 0.1, "bf16 forward off by {worst}");
    assert!(
        !exact,
        "bf16 gave the f32 result bit for bit: inputs were not rounded"
    );
    let dy = values(y.len(), 7);
    let dx = lib.conv2d_backward_data(&s, &dy, &w);
    let dw = lib.conv2d_backward(&s, &x, &dy, &w, false).dw;
    let lhs = dot(&dy, &want);
    for (name, got) in [("dx", dot(&dx, &x)), ("dw", dot(&dw, &w))] {
        assert!(
            (got - lhs).abs() < 2e-2 * lhs.abs().max(1.0),
            "bf16 {name}: {got} vs {lhs}"
        );
    }
}

#[test]
fn concurrent_calls_of_several_shapes_give_the_single_threaded_results() {
    // Threads convolving at once (evaluation workers, concurrent runs in one process) must
    // not share any buffer: every reorder and primitive takes its own scratchpad. (This test
    // did not catch the shared reorder scratchpad that made parallel training tests diverge;
    // it guards the per-call buffers of all three passes.)
    let lib = library().expect("libdnnl.so.2 not found: apt-get install libdnnl-dev");
    let shape = |cin: usize, cout: usize, hw: usize| Conv2dShape {
        n: 4,
        cin,
        hw: [hw, hw],
        cout,
        kernel: [3, 3],
        stride: [1, 1],
        padding: [1, 1],
        precision: Precision::F32,
        bias: false,
    };
    let shapes = [
        shape(16, 32, 20),
        shape(32, 64, 10),
        shape(64, 16, 12),
        shape(3, 16, 24),
    ];
    let inputs: Vec<(Vec<f32>, Vec<f32>)> = shapes
        .iter()
        .enumerate()
        .map(|(i, s)| {
            let x = values(s.n * s.cin * s.hw[0] * s.hw[1], 10 + i as u32);
            let w = values(s.cout * s.cin * 9, 20 + i as u32);
            (x, w)
        })
        .collect();
    // All three passes of shape i: the output, then the input and weight gradients as training
    // runs them, in one call (with the output standing in for the incoming gradient).
    let forward = |i: usize| {
        let s = &shapes[i];
        let (x, w) = &inputs[i];
        let y = lib.conv2d_forward(s, x, w, None);
        let g = lib.conv2d_backward(s, x, &y, w, true);
        [y, g.dx.unwrap(), g.dw].concat()
    };
    let alone: Vec<Vec<f32>> = (0..shapes.len()).map(forward).collect();
    std::thread::scope(|scope| {
        let handles: Vec<_> = (0..8)
            .map(|t| {
                let (alone, forward) = (&alone, &forward);
                scope.spawn(move || {
                    for k in 0..100 {
                        let i = (t + k) % shapes.len();
                        assert!(
                            forward(i) == alone[i],
                            "thread {t}, call {k}: shape {i} differs"
                        );
                    }
                })
            })
            .collect();
        for h in handles {
            h.join().unwrap();
        }
    });
}
