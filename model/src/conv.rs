//! Convolutions for training V, as candle custom ops on NHWC tensors: im2col / col2im around one
//! batched matmul, with the bias and the ReLU fused.
//!
//! Why: candle 0.11's CPU conv2d runs one thin GEMM per sample, and its conv_transpose2d (also
//! used by conv2d's backward) is a direct loop of dot products. Written as `im2col -> matmul` and
//! `matmul -> col2im`, the batch folds into one large GEMM, forward and backward: candle
//! differentiates the matmul, and our two ops are each other's adjoint. NHWC keeps every patch
//! row a few long contiguous copies and needs no transposes between layers. Weights keep
//! PyTorch's layouts. Tested against candle's own conv2d / conv_transpose2d, values and gradients.

use candle_core::{CpuStorage, CustomOp1, CustomOp2, Layout, Result, Shape, Tensor, bail};
use rayon::prelude::*;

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

/// `[b, h, w, c]` -> `[b * oh * ow, k * k * c (+ 1)]`, columns in (ky, kx, channel) order. With
/// `ones`, a last column of 1s lets the matmul add the bias (and give its gradient).
struct Im2Col(Geom, bool);
/// The adjoint of [`Im2Col`]: patches summed back into `[b, h, w, c]` (a ones column is ignored).
struct Col2Im(Geom, bool);

impl CustomOp1 for Im2Col {
    fn name(&self) -> &'static str {
        "im2col_nhwc"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let g = self.0;
        let x = contiguous_f32(storage, layout, g.len(), "im2col")?;
        let (oh, ow, run) = (g.oh(), g.ow(), g.k * g.c);
        let cols = g.patch() + self.1 as usize;
        let mut out = vec![0f32; g.rows() * cols];
        out.par_chunks_mut(cols).enumerate().for_each(|(r, row)| {
            let (b, oy, ox) = (r / (oh * ow), (r / ow) % oh, r % ow);
            for ky in 0..g.k {
                let src = ((b * g.h + oy * g.s + ky) * g.w + ox * g.s) * g.c;
                row[ky * run..(ky + 1) * run].copy_from_slice(&x[src..src + run]);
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

/// Sums patches into `out` (`[b, h, w, c]`), one sample per task: patches overlap only within a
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

impl CustomOp1 for Col2Im {
    fn name(&self) -> &'static str {
        "col2im_nhwc"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let g = self.0;
        let cols = g.patch() + self.1 as usize;
        let data = contiguous_f32(storage, layout, g.rows() * cols, "col2im")?;
        let mut out = vec![0f32; g.len()];
        col2im_into(g, cols, data, &mut out);
        Ok((CpuStorage::F32(out), Shape::from((g.b, g.h, g.w, g.c))))
    }

    fn bwd(&self, _arg: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(grad.contiguous()?.apply_op1(Im2Col(self.0, self.1))?))
    }
}

/// [`Col2Im`] plus a per-channel bias: one pass forward, one backward.
struct Col2ImBias(Geom);

impl CustomOp2 for Col2ImBias {
    fn name(&self) -> &'static str {
        "col2im_bias_nhwc"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let g = self.0;
        let data = contiguous_f32(s1, l1, g.rows() * g.patch(), "col2im_bias")?;
        let bias = contiguous_f32(s2, l2, g.c, "col2im_bias")?;
        let mut out: Vec<f32> = bias.iter().copied().cycle().take(g.len()).collect();
        col2im_into(g, g.patch(), data, &mut out);
        Ok((CpuStorage::F32(out), Shape::from((g.b, g.h, g.w, g.c))))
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
        let g_bias = grad.apply_op1(ChannelSum(self.0.c))?;
        Ok((Some(g_cols), Some(g_bias)))
    }
}

/// Sums of a `[..., c]` tensor over everything but the last dimension: the bias gradient
/// (forward only).
struct ChannelSum(usize);

impl CustomOp1 for ChannelSum {
    fn name(&self) -> &'static str {
        "channel_sum"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let c = self.0;
        let x = contiguous_f32(storage, layout, layout.shape().elem_count(), "channel_sum")?;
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
        Ok((
            CpuStorage::F32(out.into_iter().map(|v| v as f32).collect()),
            Shape::from(c),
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
    let cols = x.contiguous()?.apply_op1(Im2Col(g, true))?;
    let wm = w.permute((0, 2, 3, 1))?.reshape((cout, k * k * cin))?;
    let wb = Tensor::cat(&[&wm, &bias.reshape((cout, 1))?], 1)?;
    cols.matmul(&wb.t()?)?.reshape((b, g.oh(), g.ow(), cout))
}

/// `conv_transpose2d(x, w, stride) + b`, no padding; x `[b, h, w, c_in]` (NHWC),
/// w `[c_in, c_out, k, k]`; gives `[b, (h - 1) * stride + k, (w - 1) * stride + k, c_out]`.
pub fn conv_transpose2d(x: &Tensor, w: &Tensor, bias: &Tensor, stride: usize) -> Result<Tensor> {
    let (b, h, wd, c) = x.dims4()?;
    let (cin, cout, k, _) = w.dims4()?;
    if cin != c {
        bail!("conv_transpose2d: input has {c} channels, the kernel takes {cin}");
    }
    let xm = x.contiguous()?.reshape((b * h * wd, c))?;
    let wm = w.permute((0, 2, 3, 1))?.reshape((cin, k * k * cout))?;
    let cols = xm.matmul(&wm)?;
    let g = Geom {
        b,
        h: (h - 1) * stride + k,
        w: (wd - 1) * stride + k,
        c: cout,
        k,
        s: stride,
    };
    cols.apply_op2(&bias.contiguous()?, Col2ImBias(g))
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
