//! Convolutions for training V, as candle custom ops: im2col / col2im around one batched matmul.
//!
//! Why: candle 0.11's CPU conv2d runs one thin GEMM per sample, and its conv_transpose2d (also
//! used by conv2d's backward) is a direct loop of dot products. Writing both as
//! `im2col -> matmul` and `matmul -> col2im` folds the batch into one large GEMM, forward and
//! backward, because candle differentiates the matmul and our two ops are each other's adjoint.
//! Tested against candle's own conv2d / conv_transpose2d, values and gradients.

use candle_core::{CpuStorage, CustomOp1, CustomOp2, Layout, Result, Shape, Tensor, bail};
use rayon::prelude::*;

/// An image batch's geometry (NCHW), with the kernel and stride that slide over it.
#[derive(Clone, Copy, Debug)]
struct Geom {
    b: usize,
    c: usize,
    h: usize,
    w: usize,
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
    fn cols(&self) -> usize {
        self.c * self.k * self.k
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

/// `[b, c, h, w]` -> `[b * oh * ow, c * k * k (+ 1)]`, columns in (channel, ky, kx) order like
/// a PyTorch weight `[out, c, k, k]` flattened. With `ones`, a last column of 1s lets the matmul
/// add the bias too (and compute its gradient), which saves a broadcast and its reduction.
struct Im2Col(Geom, bool);
/// The adjoint of [`Im2Col`]: patches summed back into `[b, c, h, w]` (a ones column, if any,
/// is ignored).
struct Col2Im(Geom, bool);

impl CustomOp1 for Im2Col {
    fn name(&self) -> &'static str {
        "im2col"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let g = self.0;
        let x = contiguous_f32(storage, layout, g.b * g.c * g.h * g.w, "im2col")?;
        let (oh, ow) = (g.oh(), g.ow());
        let cols = g.cols() + self.1 as usize;
        let mut out = vec![0f32; g.rows() * cols];
        out.par_chunks_mut(cols).enumerate().for_each(|(r, row)| {
            let (b, oy, ox) = (r / (oh * ow), (r / ow) % oh, r % ow);
            for c in 0..g.c {
                for ky in 0..g.k {
                    let src = ((b * g.c + c) * g.h + oy * g.s + ky) * g.w + ox * g.s;
                    let dst = (c * g.k + ky) * g.k;
                    row[dst..dst + g.k].copy_from_slice(&x[src..src + g.k]);
                }
            }
            if self.1 {
                row[cols - 1] = 1.0;
            }
        });
        Ok((CpuStorage::F32(out), Shape::from((g.rows(), cols))))
    }

    fn bwd(&self, _arg: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(grad.contiguous()?.apply_op1(Col2Im(self.0, self.1))?))
    }
}

impl CustomOp1 for Col2Im {
    fn name(&self) -> &'static str {
        "col2im"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let g = self.0;
        let cols = g.cols() + self.1 as usize;
        let cols_data = contiguous_f32(storage, layout, g.rows() * cols, "col2im")?;
        let (oh, ow) = (g.oh(), g.ow());
        let mut out = vec![0f32; g.b * g.c * g.h * g.w];
        // One (sample, channel) plane per task: overlapping patches only meet inside a plane.
        out.par_chunks_mut(g.h * g.w)
            .enumerate()
            .for_each(|(p, plane)| {
                let (b, c) = (p / g.c, p % g.c);
                for oy in 0..oh {
                    for ox in 0..ow {
                        let row = &cols_data[((b * oh + oy) * ow + ox) * cols..][..cols];
                        for ky in 0..g.k {
                            let dst = (oy * g.s + ky) * g.w + ox * g.s;
                            let src = (c * g.k + ky) * g.k;
                            for kx in 0..g.k {
                                plane[dst + kx] += row[src + kx];
                            }
                        }
                    }
                }
            });
        Ok((CpuStorage::F32(out), Shape::from((g.b, g.c, g.h, g.w))))
    }

    fn bwd(&self, _arg: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(grad.contiguous()?.apply_op1(Im2Col(self.0, self.1))?))
    }
}

/// `conv2d(x, w, stride) + b` with no padding; x `[b, c_in, h, w]`, w `[c_out, c_in, k, k]`.
pub fn conv2d(x: &Tensor, w: &Tensor, bias: &Tensor, stride: usize) -> Result<Tensor> {
    let (b, c, h, wd) = x.dims4()?;
    let (cout, cin, k, _) = w.dims4()?;
    if cin != c {
        bail!("conv2d: input has {c} channels, the kernel takes {cin}");
    }
    let g = Geom {
        b,
        c,
        h,
        w: wd,
        k,
        s: stride,
    };
    let cols = x.contiguous()?.apply_op1(Im2Col(g, true))?;
    let wb = Tensor::cat(
        &[&w.reshape((cout, cin * k * k))?, &bias.reshape((cout, 1))?],
        1,
    )?;
    let y = cols.matmul(&wb.t()?)?;
    y.reshape((b, g.oh(), g.ow(), cout))?
        .permute((0, 3, 1, 2))?
        .contiguous()
}

/// `conv_transpose2d(x, w, stride) + b` with no padding; x `[b, c_in, h, w]`,
/// w `[c_in, c_out, k, k]`; the output side is `(h - 1) * stride + k`.
pub fn conv_transpose2d(x: &Tensor, w: &Tensor, bias: &Tensor, stride: usize) -> Result<Tensor> {
    let (b, c, h, wd) = x.dims4()?;
    let (cin, cout, k, _) = w.dims4()?;
    if cin != c {
        bail!("conv_transpose2d: input has {c} channels, the kernel takes {cin}");
    }
    let xm = x
        .permute((0, 2, 3, 1))?
        .contiguous()?
        .reshape((b * h * wd, c))?;
    let cols = xm.matmul(&w.reshape((cin, cout * k * k))?)?;
    let g = Geom {
        b,
        c: cout,
        h: (h - 1) * stride + k,
        w: (wd - 1) * stride + k,
        k,
        s: stride,
    };
    cols.apply_op2(&bias.contiguous()?, Col2ImBias(g))
}

/// [`Col2Im`] plus a per-channel bias, so that the bias costs one pass forward and one backward.
struct Col2ImBias(Geom);

impl CustomOp2 for Col2ImBias {
    fn name(&self) -> &'static str {
        "col2im_bias"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let g = self.0;
        let bias = contiguous_f32(s2, l2, g.c, "col2im_bias")?.to_vec();
        let (storage, shape) = Col2Im(g, false).cpu_fwd(s1, l1)?;
        let CpuStorage::F32(mut out) = storage else {
            bail!("col2im_bias: only f32 is supported")
        };
        out.par_chunks_mut(g.h * g.w)
            .enumerate()
            .for_each(|(p, plane)| {
                let b = bias[p % g.c];
                plane.iter_mut().for_each(|v| *v += b);
            });
        Ok((CpuStorage::F32(out), shape))
    }

    fn bwd(
        &self,
        _a: &Tensor,
        _b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let grad = grad.contiguous()?;
        let g_cols = grad.apply_op1(Im2Col(self.0, false))?;
        let g_bias = grad.apply_op1(ChannelSum(self.0))?;
        Ok((Some(g_cols), Some(g_bias)))
    }
}

/// Per-channel sums of a `[b, c, h, w]` tensor: the bias gradient (forward only).
struct ChannelSum(Geom);

impl CustomOp1 for ChannelSum {
    fn name(&self) -> &'static str {
        "channel_sum"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let g = self.0;
        let x = contiguous_f32(storage, layout, g.b * g.c * g.h * g.w, "channel_sum")?;
        let sums: Vec<f64> = x
            .par_chunks(g.h * g.w)
            .map(|p| p.iter().map(|&v| v as f64).sum())
            .collect();
        let mut out = vec![0f32; g.c];
        for (p, s) in sums.iter().enumerate() {
            out[p % g.c] += *s as f32;
        }
        Ok((CpuStorage::F32(out), Shape::from(g.c)))
    }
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

    /// Values and gradients (input, weight, bias) against candle's own op.
    fn check(transposed: bool, x: &[usize], w: &[usize], stride: usize) {
        let xv = Var::from_tensor(&rand_t(x, 1)).unwrap();
        let wv = Var::from_tensor(&rand_t(w, 2)).unwrap();
        let cout = if transposed { w[1] } else { w[0] };
        let bv = Var::from_tensor(&rand_t(&[cout], 3)).unwrap();
        let ours = if transposed {
            conv_transpose2d(&xv, &wv, &bv, stride).unwrap()
        } else {
            conv2d(&xv, &wv, &bv, stride).unwrap()
        };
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

    #[test]
    fn conv_transpose2d_matches_candle_values_and_gradients() {
        check(true, &[2, 5, 6, 6], &[5, 3, 4, 4], 2);
        check(true, &[2, 4, 5, 5], &[4, 3, 6, 6], 2);
    }
}
