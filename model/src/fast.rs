//! The fast inference path for frozen V and M: plain `Vec<f32>` weights, NHWC im2col and the
//! `gemm` crate, bias folded into the GEMM and ReLU fused after it.
//!
//! Why not candle here: candle's CPU conv2d runs one thin GEMM per sample and allocates per
//! element-wise op (see `shared/notes/dependencies.md`); this path is checked against candle's
//! output to 1e-5 in the tests.
//!
//! Why the work is cut into fixed tiles: every GEMM call has a shape that depends only on the
//! layer (never on the batch size or the thread count), and each call runs single-threaded. So a
//! frame's latent is bit-identical whether it is encoded alone or in a batch of 32, on 1 thread
//! or 16: the determinism contract (an evaluation depends only on its name) holds for batched
//! workers. Parallelism comes from running tiles or frames on rayon's pool.

use anyhow::{Result, ensure};
use rayon::prelude::*;

use crate::config::{KERNEL, MemoryConfig, STRIDE, VaeConfig};
use crate::memory::Memory;
use crate::params::to_vec;
use crate::vae::{Vae, input_pixels};

const TILE_ROWS: usize = 256;
const TILE_COLS: usize = 64;
/// Frames per GEMM of the mean/log-variance head. Its weights (9 MB at paper sizes) are read
/// once per tile instead of once per frame; a fixed tile keeps a frame's latent independent of
/// the batch it came in (a lone frame is padded with zero rows).
const HEAD_ROWS: usize = 8;
const HEAD_COLS: usize = 128;

/// `dst[m x n] += lhs[m x k] * rhs[k x n]`, all row-major with the given row strides.
///
/// # Safety
/// The pointers must address matrices of these sizes and strides, `dst` not aliasing the others.
#[allow(clippy::too_many_arguments)]
unsafe fn gemm_acc(
    m: usize,
    n: usize,
    k: usize,
    dst: *mut f32,
    dst_rs: usize,
    lhs: *const f32,
    lhs_rs: usize,
    rhs: *const f32,
    rhs_rs: usize,
) {
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst,
            1,
            dst_rs as isize,
            true,
            lhs,
            1,
            lhs_rs as isize,
            rhs,
            1,
            rhs_rs as isize,
            1.0,
            1.0,
            false,
            false,
            false,
            gemm::Parallelism::None,
        )
    }
}

/// A raw pointer that may cross threads: tiles write disjoint parts of one buffer.
#[derive(Clone, Copy)]
struct SendPtr(*mut f32);
unsafe impl Send for SendPtr {}
unsafe impl Sync for SendPtr {}

impl SendPtr {
    /// The pointer `offset` elements on. A method, so that closures capture the whole
    /// (Send) wrapper rather than its raw-pointer field.
    ///
    /// # Safety
    /// As for `pointer::add`.
    unsafe fn at(self, offset: usize) -> *mut f32 {
        unsafe { self.0.add(offset) }
    }
}

struct ConvLayer {
    cin: usize,
    cout: usize,
    in_side: usize,
    out_side: usize,
    /// `[k * k * cin, cout]` row-major, rows in (ky, kx, channel) order to match the im2col.
    w: Vec<f32>,
    b: Vec<f32>,
    /// (first row, rows, first column, columns) of each GEMM tile.
    tiles: Vec<(usize, usize, usize, usize)>,
}

impl ConvLayer {
    fn kdim(&self) -> usize {
        KERNEL * KERNEL * self.cin
    }
    fn rows(&self) -> usize {
        self.out_side * self.out_side
    }

    /// NHWC im2col of one sample: row (oy, ox), columns (ky, kx, channel). For fixed (oy, ox, ky)
    /// the 4 kernel columns are adjacent pixels, so each copy is one contiguous run.
    fn im2col(&self, input: &[f32], col: &mut [f32]) {
        let run = KERNEL * self.cin;
        let kdim = self.kdim();
        for oy in 0..self.out_side {
            for ox in 0..self.out_side {
                let row = &mut col[(oy * self.out_side + ox) * kdim..][..kdim];
                for ky in 0..KERNEL {
                    let start = ((oy * STRIDE + ky) * self.in_side + ox * STRIDE) * self.cin;
                    row[ky * run..(ky + 1) * run].copy_from_slice(&input[start..start + run]);
                }
            }
        }
    }

    fn prefill_bias(&self, out: &mut [f32]) {
        for row in out.chunks_exact_mut(self.cout) {
            row.copy_from_slice(&self.b);
        }
    }

    /// One tile of `out = relu(col * w + b)` (out prefilled with the bias).
    fn tile(&self, t: (usize, usize, usize, usize), col: &[f32], out: SendPtr) {
        let (r0, nr, c0, nc) = t;
        let kdim = self.kdim();
        assert!(col.len() >= (r0 + nr) * kdim);
        // SAFETY: the tile lies inside `out` (rows() x cout), `col` (rows() x kdim) and `w`
        // (kdim x cout); tiles of one layer do not overlap, so concurrent tiles write disjoint
        // elements.
        unsafe {
            let dst = out.0.add(r0 * self.cout + c0);
            gemm_acc(
                nr,
                nc,
                kdim,
                dst,
                self.cout,
                col.as_ptr().add(r0 * kdim),
                kdim,
                self.w.as_ptr().add(c0),
                self.cout,
            );
            for r in 0..nr {
                for c in 0..nc {
                    let p = dst.add(r * self.cout + c);
                    if *p < 0.0 {
                        *p = 0.0;
                    }
                }
            }
        }
    }
}

/// The encoder of a frozen [`Vae`]: frames in, mean and log-variance of z out.
pub struct FastEncoder {
    side: usize,
    latent: usize,
    layers: Vec<ConvLayer>,
    /// `[flat, 2 * latent]`: mean columns then log-variance columns; rows in (y, x, channel)
    /// order because our feature maps are NHWC while PyTorch flattens (channel, y, x).
    head_w: Vec<f32>,
    head_b: Vec<f32>,
}

impl FastEncoder {
    pub fn from_vae(vae: &Vae) -> Result<Self> {
        let cfg: &VaeConfig = &vae.config;
        let sides = cfg.encoder_sides();
        let ins = [3, cfg.channels[0], cfg.channels[1], cfg.channels[2]];
        let mut layers = Vec::new();
        for i in 0..4 {
            let (cin, cout) = (ins[i], cfg.channels[i]);
            let w = to_vec(&vae.weight(&format!("enc.{i}.weight"))?)?;
            let mut packed = vec![0f32; KERNEL * KERNEL * cin * cout];
            for co in 0..cout {
                for ci in 0..cin {
                    for ky in 0..KERNEL {
                        for kx in 0..KERNEL {
                            let src = ((co * cin + ci) * KERNEL + ky) * KERNEL + kx;
                            packed[((ky * KERNEL + kx) * cin + ci) * cout + co] = w[src];
                        }
                    }
                }
            }
            let out_side = sides[i + 1];
            let rows = out_side * out_side;
            let mut tiles = Vec::new();
            for r0 in (0..rows).step_by(TILE_ROWS) {
                for c0 in (0..cout).step_by(TILE_COLS) {
                    tiles.push((r0, TILE_ROWS.min(rows - r0), c0, TILE_COLS.min(cout - c0)));
                }
            }
            layers.push(ConvLayer {
                cin,
                cout,
                in_side: sides[i],
                out_side,
                w: packed,
                b: to_vec(&vae.weight(&format!("enc.{i}.bias"))?)?,
                tiles,
            });
        }
        let (l, s, ch) = (cfg.latent, sides[4], cfg.channels[3]);
        let flat = cfg.flat();
        let mut head_w = vec![0f32; flat * 2 * l];
        for (half, name) in ["mu", "logvar"].iter().enumerate() {
            let w = to_vec(&vae.weight(&format!("{name}.weight"))?)?;
            for o in 0..l {
                for c in 0..ch {
                    for p in 0..s * s {
                        head_w[(p * ch + c) * 2 * l + half * l + o] = w[o * flat + c * s * s + p];
                    }
                }
            }
        }
        let mut head_b = to_vec(&vae.weight("mu.bias")?)?;
        head_b.extend(to_vec(&vae.weight("logvar.bias")?)?);
        Ok(Self {
            side: cfg.image_size,
            latent: l,
            layers,
            head_w,
            head_b,
        })
    }

    pub fn latent(&self) -> usize {
        self.latent
    }

    pub fn image_size(&self) -> usize {
        self.side
    }

    fn check(&self, frames: &[&[u8]]) -> Result<()> {
        let want = self.side * self.side * 3;
        for (i, f) in frames.iter().enumerate() {
            ensure!(
                f.len() == want,
                "frame {i} has {} bytes, the model takes {s}x{s}x3 = {want}",
                f.len(),
                s = self.side
            );
        }
        Ok(())
    }

    /// Means of z for each frame (`H x W x 3` bytes, row-major): `[frames.len() * latent]`.
    pub fn encode_mean(&self, frames: &[&[u8]]) -> Result<Vec<f32>> {
        let both = self.encode(frames)?;
        let l = self.latent;
        Ok(both
            .chunks_exact(2 * l)
            .flat_map(|r| r[..l].iter().copied())
            .collect())
    }

    /// Mean and log-variance of z for each frame: `[frames.len() * 2 * latent]`, per frame the
    /// mean then the log-variance.
    pub fn encode(&self, frames: &[&[u8]]) -> Result<Vec<f32>> {
        self.check(frames)?;
        let two_l = 2 * self.latent;
        let flat = self.head_w.len() / two_l;
        // Rows for the head, padded with zeros to whole tiles of HEAD_ROWS frames.
        let padded = frames.len().div_ceil(HEAD_ROWS) * HEAD_ROWS;
        let mut features = vec![0f32; padded * flat];
        let threads = rayon::current_num_threads();
        if frames.len() >= threads && frames.len() > 1 {
            // Enough frames to keep every thread busy: one frame per task, tiles in sequence.
            features
                .par_chunks_mut(flat)
                .zip(frames.par_iter())
                .for_each(|(o, f)| self.features(f, o, false));
        } else {
            for (o, f) in features.chunks_mut(flat).zip(frames) {
                self.features(f, o, threads > 1);
            }
        }
        // Head tiles: HEAD_ROWS frames x HEAD_COLS outputs, so that even one frame's head
        // spreads over the threads.
        let mut out = vec![0f32; padded * two_l];
        for row in out.chunks_exact_mut(two_l) {
            row.copy_from_slice(&self.head_b);
        }
        let dst = SendPtr(out.as_mut_ptr());
        let tiles: Vec<(usize, usize)> = (0..padded)
            .step_by(HEAD_ROWS)
            .flat_map(|r0| (0..two_l).step_by(HEAD_COLS).map(move |c0| (r0, c0)))
            .collect();
        tiles.par_iter().for_each(|&(r0, c0)| {
            let nc = HEAD_COLS.min(two_l - c0);
            // SAFETY: features is padded x flat, head_w is flat x 2l, out is padded x 2l; tiles
            // write disjoint blocks of out.
            unsafe {
                gemm_acc(
                    HEAD_ROWS,
                    nc,
                    flat,
                    dst.at(r0 * two_l + c0),
                    two_l,
                    features.as_ptr().add(r0 * flat),
                    flat,
                    self.head_w.as_ptr().add(c0),
                    two_l,
                )
            };
        });
        out.truncate(frames.len() * two_l);
        Ok(out)
    }

    /// The last conv layer's feature map of one frame, flattened (y, x, channel) into `out`.
    fn features(&self, frame: &[u8], out: &mut [f32], parallel_tiles: bool) {
        // Buffers are kept per thread: fresh multi-megabyte allocations would page-fault on
        // every frame. They are taken out while in use, so a re-entrant call (rayon may run
        // another frame on this thread while it waits for tiles) just allocates its own.
        thread_local! {
            static SCRATCH: std::cell::RefCell<[Vec<f32>; 3]> =
                const { std::cell::RefCell::new([Vec::new(), Vec::new(), Vec::new()]) };
        }
        let mut bufs = SCRATCH.with_borrow_mut(std::mem::take);
        let [act, col, next] = &mut bufs;
        act.clear();
        input_pixels(frame, act);
        for layer in &self.layers {
            col.resize(layer.rows() * layer.kdim(), 0.0);
            layer.im2col(act, col);
            next.resize(layer.rows() * layer.cout, 0.0);
            layer.prefill_bias(next);
            let dst = SendPtr(next.as_mut_ptr());
            if parallel_tiles {
                layer
                    .tiles
                    .par_iter()
                    .for_each(|&t| layer.tile(t, col, dst));
            } else {
                for &t in &layer.tiles {
                    layer.tile(t, col, dst);
                }
            }
            std::mem::swap(act, next);
        }
        out.copy_from_slice(act);
        SCRATCH.with_borrow_mut(|s| *s = bufs);
    }
}

/// The LSTM of a frozen [`Memory`], one step at a time (the head is not needed to drive).
pub struct FastMemory {
    pub config: MemoryConfig,
    /// `[input + hidden, 4 * hidden]`: `W_ih^T` stacked on `W_hh^T`, so one GEMM gives the gates.
    w: Vec<f32>,
    /// `b_ih + b_hh`.
    b: Vec<f32>,
}

/// The LSTM state of one episode.
#[derive(Clone, Debug, PartialEq)]
pub struct LstmState {
    pub h: Vec<f32>,
    pub c: Vec<f32>,
}

impl LstmState {
    pub fn zeros(hidden: usize) -> Self {
        Self {
            h: vec![0.0; hidden],
            c: vec![0.0; hidden],
        }
    }
}

impl FastMemory {
    pub fn from_memory(m: &Memory) -> Result<Self> {
        let cfg = m.config.clone();
        let (inp, h) = (cfg.input(), cfg.hidden);
        let w_ih = to_vec(&m.weight("lstm.weight_ih")?)?;
        let w_hh = to_vec(&m.weight("lstm.weight_hh")?)?;
        let mut w = vec![0f32; (inp + h) * 4 * h];
        for g in 0..4 * h {
            for i in 0..inp {
                w[i * 4 * h + g] = w_ih[g * inp + i];
            }
            for j in 0..h {
                w[(inp + j) * 4 * h + g] = w_hh[g * h + j];
            }
        }
        let b: Vec<f32> = to_vec(&m.weight("lstm.bias_ih")?)?
            .iter()
            .zip(to_vec(&m.weight("lstm.bias_hh")?)?)
            .map(|(a, b)| a + b)
            .collect();
        Ok(Self { config: cfg, w, b })
    }

    /// Advances `state` by one step on input `[z, action]`.
    pub fn step(&self, z: &[f32], action: [f32; 2], state: &mut LstmState) {
        let (inp, h) = (self.config.input(), self.config.hidden);
        debug_assert_eq!(z.len(), self.config.latent);
        let mut x = Vec::with_capacity(inp + h);
        x.extend_from_slice(z);
        x.extend_from_slice(&action);
        x.extend_from_slice(&state.h);
        let mut g = self.b.clone();
        // SAFETY: x is 1 x (inp + h), w is (inp + h) x 4h, g is 1 x 4h.
        unsafe {
            gemm_acc(
                1,
                4 * h,
                inp + h,
                g.as_mut_ptr(),
                4 * h,
                x.as_ptr(),
                inp + h,
                self.w.as_ptr(),
                4 * h,
            )
        };
        let sigmoid = |v: f32| 1.0 / (1.0 + (-v).exp());
        for j in 0..h {
            let i = sigmoid(g[j]);
            let f = sigmoid(g[h + j]);
            let cell = g[2 * h + j].tanh();
            let o = sigmoid(g[3 * h + j]);
            state.c[j] = f * state.c[j] + i * cell;
            state.h[j] = o * state.c[j].tanh();
        }
    }
}
