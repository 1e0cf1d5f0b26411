//! Convolutions for training V, as candle custom ops on NHWC tensors, and a fused ReLU.
//!
//! Why: candle 0.11's CPU conv2d runs one thin GEMM per sample, and its conv_transpose2d (also
//! used by conv2d's backward) is a direct loop of dot products. Here each (transposed)
//! convolution is one op: im2col / col2im around one GEMM (`gemm` crate) over the whole batch,
//! with the bias folded in, forward and backward. Candle's graph never holds the large patch
//! matrix, which would cost it extra passes for gradient bookkeeping. NHWC keeps every patch row
//! a few long contiguous copies and needs no transposes between layers. Weights keep PyTorch's
//! layouts. Tested against candle's own conv2d / conv_transpose2d, values and gradients.

use candle_core::{
    CpuStorage, CustomOp1, CustomOp2, CustomOp3, Layout, Result, Shape, Tensor, bail,
};
use rayon::prelude::*;
use std::cell::Cell;

/// An NHWC image batch's geometry, with the kernel and stride that slide over it.
#[derive(Clone, Copy, Debug)]
struct Geom {
    b: usize,
    h: usize,
    w: usize,
    c: usize,
    k: usize,
    s: usize,
}

impl Geom {
    fn oh(&self) -> usize {
        (self.h - self.k) / self.s + 1
    }
    fn ow(&self) -> usize {
        (self.w - self.k) / self.s + 1
    }
    fn rows(&self) -> usize {
        self.b * self.oh() * self.ow()
    }
    fn patch(&self) -> usize {
        self.k * self.k * self.c
    }
    fn len(&self) -> usize {
        self.b * self.h * self.w * self.c
    }
}

fn contiguous_f32<'a>(
    storage: &'a CpuStorage,
    layout: &Layout,
    len: usize,
    op: &str,
) -> Result<&'a [f32]> {
    let CpuStorage::F32(data) = storage else {
        bail!("{op}: only f32 is supported")
    };
    let Some((start, end)) = layout.contiguous_offsets() else {
        bail!("{op}: input must be contiguous")
    };
    if end - start != len {
        bail!("{op}: input has {} elements, expected {len}", end - start);
    }
    Ok(&data[start..end])
}

thread_local! {
    /// The patch matrix of this thread's last op, kept for its next. At paper sizes they are
    /// 25-60 MB, above glibc's largest mmap threshold ([`support::malloc`]), so a fresh one would
    /// be mapped and faulted in page by page on every op.
    static PATCHES: Cell<Vec<f32>> = const { Cell::new(Vec::new()) };
}

/// Runs `f` on a zeroed scratch slice of `len` values, reusing this thread's patch buffer (a
/// nested call gets a fresh one).
fn with_patches<R>(len: usize, f: impl FnOnce(&mut [f32]) -> R) -> R {
    let mut buf = PATCHES.take();
    buf.clear();
    buf.resize(len, 0.0);
    let r = f(&mut buf);
    PATCHES.set(buf);
    r
}

/// `[b, h, w, c]` -> `[b * oh * ow, k * k * c]` patches into `out`, columns in (ky, kx,
/// channel) order; each kernel row is one contiguous run of `k * c` values.
fn im2col_into(g: Geom, x: &[f32], out: &mut [f32]) {
    let (oh, ow, run) = (g.oh(), g.ow(), g.k * g.c);
    out.par_chunks_mut(g.patch())
        .enumerate()
        .for_each(|(r, row)| {
            let (b, oy, ox) = (r / (oh * ow), (r / ow) % oh, r % ow);
            for ky in 0..g.k {
                let src = ((b * g.h + oy * g.s + ky) * g.w + ox * g.s) * g.c;
                row[ky * run..(ky + 1) * run].copy_from_slice(&x[src..src + run]);
            }
        });
}

/// The adjoint of [`im2col_into`]: sums patches into `out` (`[b, h, w, c]`), one sample per task: patches overlap only within a
/// sample.
fn col2im_into(g: Geom, cols: usize, data: &[f32], out: &mut [f32]) {
    let (oh, ow, run) = (g.oh(), g.ow(), g.k * g.c);
    out.par_chunks_mut(g.h * g.w * g.c)
        .enumerate()
        .for_each(|(b, img)| {
            for oy in 0..oh {
                for ox in 0..ow {
                    let row = &data[((b * oh + oy) * ow + ox) * cols..][..cols];
                    for ky in 0..g.k {
                        let dst = ((oy * g.s + ky) * g.w + ox * g.s) * g.c;
                        for (o, v) in img[dst..dst + run]
                            .iter_mut()
                            .zip(&row[ky * run..(ky + 1) * run])
                        {
                            *o += v;
                        }
                    }
                }
            }
        });
}

/// `dst[m x n] (+)= lhs[m x k] * rhs[k x n]` with the given row and column strides, on rayon's
/// pool.
#[allow(clippy::too_many_arguments)]
fn matmul(
    (m, n, k): (usize, usize, usize),
    dst: &mut [f32],
    accumulate: bool,
    lhs: &[f32],
    (lhs_rs, lhs_cs): (usize, usize),
    rhs: &[f32],
    (rhs_rs, rhs_cs): (usize, usize),
) {
    let last = |rows: usize, cols: usize, rs: usize, cs: usize| (rows - 1) * rs + (cols - 1) * cs;
    assert!(
        dst.len() >= m * n
            && lhs.len() > last(m, k, lhs_rs, lhs_cs)
            && rhs.len() > last(k, n, rhs_rs, rhs_cs)
    );
    let threads = rayon::current_num_threads();
    let par = if threads > 1 {
        gemm::Parallelism::Rayon(threads)
    } else {
        gemm::Parallelism::None
    };
    // SAFETY: the assertion above keeps every access inside the three slices.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            n as isize,
            accumulate,
            lhs.as_ptr(),
            lhs_cs as isize,
            lhs_rs as isize,
            rhs.as_ptr(),
            rhs_cs as isize,
            rhs_rs as isize,
            1.0,
            1.0,
            false,
            false,
            false,
            par,
        )
    }
}

fn values(t: &Tensor) -> Result<Vec<f32>> {
    t.flatten_all()?.to_vec1::<f32>()
}

fn tensor(v: Vec<f32>, shape: &[usize]) -> Result<Tensor> {
    Tensor::from_vec(v, shape, &candle_core::Device::Cpu)
}

fn channel_sums(x: &[f32], c: usize) -> Vec<f32> {
    let partial: Vec<Vec<f64>> = x
        .par_chunks(c * 1024)
        .map(|chunk| {
            let mut s = vec![0f64; c];
            for px in chunk.chunks_exact(c) {
                s.iter_mut().zip(px).for_each(|(a, &v)| *a += v as f64);
            }
            s
        })
        .collect();
    let mut out = vec![0f64; c];
    for p in partial {
        out.iter_mut().zip(p).for_each(|(a, v)| *a += v);
    }
    out.into_iter().map(|v| v as f32).collect()
}

/// One whole convolution as a single op, so that candle's graph never holds the (large) patch
/// matrix: x `[b, h, w, c_in]`, weights `[c_out, k * k * c_in]` in (ky, kx, c_in) order, bias.
struct ConvOp(Geom, usize);

impl CustomOp3 for ConvOp {
    fn name(&self) -> &'static str {
        "conv2d_nhwc"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (g, cout) = (self.0, self.1);
        let x = contiguous_f32(s1, l1, g.len(), "conv2d")?;
        let w = contiguous_f32(s2, l2, cout * g.patch(), "conv2d")?;
        let b = contiguous_f32(s3, l3, cout, "conv2d")?;
        let mut y: Vec<f32> = b.iter().copied().cycle().take(g.rows() * cout).collect();
        with_patches(g.rows() * g.patch(), |cols| {
            im2col_into(g, x, cols);
            matmul(
                (g.rows(), cout, g.patch()),
                &mut y,
                true,
                cols,
                (g.patch(), 1),
                w,
                (1, g.patch()),
            )
        });
        Ok((CpuStorage::F32(y), Shape::from((g.b, g.oh(), g.ow(), cout))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _b: &Tensor,
        _y: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (g, cout, kk) = (self.0, self.1, self.0.patch());
        // The frames entering the first layer need no gradient: skip that half of the work.
        let gx = if x.track_op() {
            let (w, gy) = (values(w)?, values(grad)?);
            let mut gx = vec![0f32; g.len()];
            with_patches(g.rows() * kk, |gcols| {
                matmul(
                    (g.rows(), kk, cout),
                    gcols,
                    false,
                    &gy,
                    (cout, 1),
                    &w,
                    (kk, 1),
                );
                col2im_into(g, kk, gcols, &mut gx);
            });
            Some(tensor(gx, &[g.b, g.h, g.w, g.c])?)
        } else {
            None
        };
        let (x, gy) = (values(x)?, values(grad)?);
        let mut gw = vec![0f32; cout * kk];
        with_patches(g.rows() * kk, |cols| {
            im2col_into(g, &x, cols);
            matmul(
                (cout, kk, g.rows()),
                &mut gw,
                false,
                &gy,
                (1, cout),
                cols,
                (kk, 1),
            );
        });
        let gb = channel_sums(&gy, cout);
        Ok((
            gx,
            Some(tensor(gw, &[cout, kk])?),
            Some(tensor(gb, &[cout])?),
        ))
    }
}

/// One whole transposed convolution as a single op: x `[b, h, w, c_in]`, weights
/// `[c_in, k * k * c_out]` in (ky, kx, c_out) order, bias; `self.0` is the output's geometry.
struct DeconvOp(Geom, usize);

impl CustomOp3 for DeconvOp {
    fn name(&self) -> &'static str {
        "conv_transpose2d_nhwc"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (g, cin) = (self.0, self.1);
        let x = contiguous_f32(s1, l1, g.rows() * cin, "conv_transpose2d")?;
        let w = contiguous_f32(s2, l2, cin * g.patch(), "conv_transpose2d")?;
        let b = contiguous_f32(s3, l3, g.c, "conv_transpose2d")?;
        let mut y: Vec<f32> = b.iter().copied().cycle().take(g.len()).collect();
        with_patches(g.rows() * g.patch(), |cols| {
            let patch = g.patch();
            matmul(
                (g.rows(), patch, cin),
                cols,
                false,
                x,
                (cin, 1),
                w,
                (patch, 1),
            );
            col2im_into(g, patch, cols, &mut y);
        });
        Ok((CpuStorage::F32(y), Shape::from((g.b, g.h, g.w, g.c))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _b: &Tensor,
        _y: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (g, cin, kk) = (self.0, self.1, self.0.patch());
        let (x, w, gy) = (values(x)?, values(w)?, values(grad)?);
        let mut gx = vec![0f32; g.rows() * cin];
        let mut gw = vec![0f32; cin * kk];
        with_patches(g.rows() * kk, |gcols| {
            im2col_into(g, &gy, gcols);
            matmul(
                (g.rows(), cin, kk),
                &mut gx,
                false,
                gcols,
                (kk, 1),
                &w,
                (1, kk),
            );
            matmul(
                (cin, kk, g.rows()),
                &mut gw,
                false,
                &x,
                (1, cin),
                gcols,
                (kk, 1),
            );
        });
        let gb = channel_sums(&gy, g.c);
        let (oh, ow) = (g.oh(), g.ow());
        Ok((
            Some(tensor(gx, &[g.b, oh, ow, cin])?),
            Some(tensor(gw, &[cin, kk])?),
            Some(tensor(gb, &[g.c])?),
        ))
    }
}

/// `conv2d(x, w, stride) + b`, no padding; x `[b, h, w, c_in]` (NHWC), w `[c_out, c_in, k, k]`;
/// gives `[b, oh, ow, c_out]`.
pub fn conv2d(x: &Tensor, w: &Tensor, bias: &Tensor, stride: usize) -> Result<Tensor> {
    let (b, h, wd, c) = x.dims4()?;
    let (cout, cin, k, _) = w.dims4()?;
    if cin != c {
        bail!("conv2d: input has {c} channels, the kernel takes {cin}");
    }
    let g = Geom {
        b,
        h,
        w: wd,
        c,
        k,
        s: stride,
    };
    let wm = w
        .permute((0, 2, 3, 1))?
        .contiguous()?
        .reshape((cout, k * k * cin))?;
    x.contiguous()?
        .apply_op3(&wm, &bias.contiguous()?, ConvOp(g, cout))
}

/// `conv_transpose2d(x, w, stride) + b`, no padding; x `[b, h, w, c_in]` (NHWC),
/// w `[c_in, c_out, k, k]`; gives `[b, (h - 1) * stride + k, (w - 1) * stride + k, c_out]`.
pub fn conv_transpose2d(x: &Tensor, w: &Tensor, bias: &Tensor, stride: usize) -> Result<Tensor> {
    let (b, h, wd, c) = x.dims4()?;
    let (cin, cout, k, _) = w.dims4()?;
    if cin != c {
        bail!("conv_transpose2d: input has {c} channels, the kernel takes {cin}");
    }
    let wm = w
        .permute((0, 2, 3, 1))?
        .contiguous()?
        .reshape((cin, k * k * cout))?;
    let g = Geom {
        b,
        h: (h - 1) * stride + k,
        w: (wd - 1) * stride + k,
        c: cout,
        k,
        s: stride,
    };
    x.contiguous()?
        .apply_op3(&wm, &bias.contiguous()?, DeconvOp(g, cin))
}

/// ReLU as one pass forward and one backward (candle's takes three tensor ops backward).
pub fn relu(x: &Tensor) -> Result<Tensor> {
    x.contiguous()?.apply_op1(Relu)
}

struct Relu;

impl CustomOp1 for Relu {
    fn name(&self) -> &'static str {
        "relu_fused"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = contiguous_f32(storage, layout, layout.shape().elem_count(), "relu")?;
        let out: Vec<f32> = x.par_iter().map(|&v| v.max(0.0)).collect();
        Ok((CpuStorage::F32(out), layout.shape().clone()))
    }

    fn bwd(&self, _arg: &Tensor, res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(
            grad.contiguous()?.apply_op2(&res.contiguous()?, ReluGrad)?,
        ))
    }
}

/// `grad * (relu output > 0)` (forward only).
struct ReluGrad;

impl CustomOp2 for ReluGrad {
    fn name(&self) -> &'static str {
        "relu_grad"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let n = l1.shape().elem_count();
        let (g, y) = (
            contiguous_f32(s1, l1, n, "relu_grad")?,
            contiguous_f32(s2, l2, n, "relu_grad")?,
        );
        let out: Vec<f32> = g
            .par_iter()
            .zip(y.par_iter())
            .map(|(&g, &y)| if y > 0.0 { g } else { 0.0 })
            .collect();
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};
    use rand::{Rng, SeedableRng};

    fn rand_t(shape: &[usize], seed: u64) -> Tensor {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let n = shape.iter().product();
        let v: Vec<f32> = (0..n).map(|_| rng.random_range(-1.0..1.0)).collect();
        Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
    }

    fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
        (a - b)
            .unwrap()
            .abs()
            .unwrap()
            .flatten_all()
            .unwrap()
            .max(0)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
    }

    /// Values and gradients (input, weight, bias) against candle's own NCHW op.
    fn check(transposed: bool, x: &[usize], w: &[usize], stride: usize) {
        let xv = Var::from_tensor(&rand_t(x, 1)).unwrap();
        let wv = Var::from_tensor(&rand_t(w, 2)).unwrap();
        let cout = if transposed { w[1] } else { w[0] };
        let bv = Var::from_tensor(&rand_t(&[cout], 3)).unwrap();
        let nhwc = xv.permute((0, 2, 3, 1)).unwrap();
        let ours = if transposed {
            conv_transpose2d(&nhwc, &wv, &bv, stride).unwrap()
        } else {
            conv2d(&nhwc, &wv, &bv, stride).unwrap()
        };
        let ours = ours.permute((0, 3, 1, 2)).unwrap();
        let b4 = bv.as_tensor().reshape((1, cout, 1, 1)).unwrap();
        let theirs = if transposed {
            xv.conv_transpose2d(&wv, 0, 0, stride, 1).unwrap()
        } else {
            xv.conv2d(&wv, 0, stride, 1, 1).unwrap()
        }
        .broadcast_add(&b4)
        .unwrap();
        assert_eq!(ours.dims(), theirs.dims());
        assert!(
            max_diff(&ours, &theirs) < 1e-4,
            "values differ by {}",
            max_diff(&ours, &theirs)
        );
        let r = rand_t(ours.dims(), 4);
        let g1 = (&ours * &r).unwrap().sum_all().unwrap().backward().unwrap();
        let g2 = (&theirs * &r)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        for (name, v) in [("x", &xv), ("w", &wv), ("b", &bv)] {
            let (a, b) = (g1.get(v).unwrap(), g2.get(v).unwrap());
            let d = max_diff(a, b);
            assert!(d < 1e-3, "gradient of {name} differs by {d}");
        }
    }

    #[test]
    fn conv2d_matches_candle_values_and_gradients() {
        check(false, &[2, 3, 14, 14], &[5, 3, 4, 4], 2);
        check(false, &[3, 4, 9, 9], &[2, 4, 3, 3], 1);
    }

    #[test]
    fn conv_transpose2d_matches_candle_values_and_gradients() {
        check(true, &[2, 5, 6, 6], &[5, 3, 4, 4], 2);
        check(true, &[2, 4, 5, 5], &[4, 3, 6, 6], 2);
    }

    #[test]
    fn relu_matches_candle_values_and_gradients() {
        let x = Var::from_tensor(&rand_t(&[3, 4, 5], 7)).unwrap();
        let r = rand_t(&[3, 4, 5], 8);
        let (ours, theirs) = (relu(&x).unwrap(), x.relu().unwrap());
        assert_eq!(max_diff(&ours, &theirs), 0.0);
        let g1 = (&ours * &r).unwrap().sum_all().unwrap().backward().unwrap();
        let g2 = (&theirs * &r)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        assert_eq!(max_diff(g1.get(&x).unwrap(), g2.get(&x).unwrap()), 0.0);
    }
}
