//! VGGT's matrix products on the CPU, each with the element-wise work around it folded into
//! parallel passes: `x·Wᵀ + b` with a GELU and bf16 rounding after it, the split of a fused qkv
//! product into normalised, rotated heads, the merge of the heads and the scaled residual.
//!
//! On the CPU the activations stay f32. Where PyTorch's autocast hands on a bf16 tensor, the values
//! are rounded to the nearest bf16 (ties to even) in place, so they are the numbers of a bf16 tensor
//! without a narrowing copy and a widening copy around every product (candle's conversions run on one
//! core). bf16 weights are widened into a scratch buffer that is reused from product to product, so a
//! product allocates only its output.

use std::cell::RefCell;
use std::mem::MaybeUninit;

use candle_core::{CpuStorage, D, DType, Device, Result, Storage, Tensor};
use half::{bf16, f16};
use rayon::prelude::*;

use super::cpu_kernels::{WeightValue, gelu_slice, rows_dot};

/// Values handed to one rayon task at a time by the element-wise passes.
const TASK_VALUES: usize = 1 << 15;

/// The nearest bf16 of `v` (ties to even), as f32; NaN stays NaN.
#[inline(always)]
pub(crate) fn round_bf16(v: f32) -> f32 {
    let bits = v.to_bits();
    let rounded = bits.wrapping_add(0x7fff + ((bits >> 16) & 1)) & 0xffff_0000;
    f32::from_bits(if bits & 0x7fff_ffff > 0x7f80_0000 {
        bits
    } else {
        rounded
    })
}

fn round_slice(values: &mut [f32]) {
    values.iter_mut().for_each(|v| *v = round_bf16(*v));
}

/// `len` values written in parallel, chunk `i` (of `chunk` values; the last may be shorter) by
/// `fill(i, values)`, which must write every value. The allocation is not zeroed first: under
/// [`HeapReuse`] outputs reuse freed blocks, which calloc would clear on one core.
pub(crate) fn par_filled(
    len: usize,
    chunk: usize,
    fill: impl Fn(usize, &mut [MaybeUninit<f32>]) + Sync,
) -> Vec<f32> {
    let mut v = Vec::with_capacity(len);
    let spare = &mut v.spare_capacity_mut()[..len];
    spare
        .par_chunks_mut(chunk.max(1))
        .enumerate()
        .for_each(|(i, c)| fill(i, c));
    // SAFETY: `fill` wrote every value of the first `len`.
    unsafe { v.set_len(len) };
    v
}

/// `len` zeros, written in parallel (see [`par_filled`]).
pub(crate) fn zeroed(len: usize) -> Vec<f32> {
    par_filled(len, TASK_VALUES, |_, c| c.fill(MaybeUninit::new(0.0)))
}

/// Writes `row` into each `row.len()` values of `dst` (a whole number of rows).
fn write_rows(dst: &mut [MaybeUninit<f32>], row: &[f32]) {
    // A partial row would leave values unwritten that `par_filled` then hands out.
    assert!(
        if row.is_empty() {
            dst.is_empty()
        } else {
            dst.len().is_multiple_of(row.len())
        },
        "{} values are not whole rows of {}",
        dst.len(),
        row.len()
    );
    for d in dst.chunks_exact_mut(row.len().max(1)) {
        for (d, &v) in d.iter_mut().zip(row) {
            d.write(v);
        }
    }
}

/// The contiguous values of a CPU tensor in its stored dtype.
enum Values<'a> {
    F32(&'a [f32]),
    Bf16(&'a [bf16]),
    F16(&'a [f16]),
}

impl Values<'_> {
    fn len(&self) -> usize {
        match self {
            Values::F32(v) => v.len(),
            Values::Bf16(v) => v.len(),
            Values::F16(v) => v.len(),
        }
    }

    /// Writes values `start..start + dst.len()` as f32 into `dst`, rounded to bf16 when `round`
    /// (bf16 values are already).
    fn convert_into(&self, start: usize, dst: &mut [f32], round: bool) {
        let end = start + dst.len();
        match self {
            Values::F32(src) => {
                dst.copy_from_slice(&src[start..end]);
                if round {
                    round_slice(dst);
                }
            }
            Values::Bf16(src) => dst
                .iter_mut()
                .zip(&src[start..end])
                .for_each(|(d, s)| *d = s.to_f32()),
            Values::F16(src) => dst
                .iter_mut()
                .zip(&src[start..end])
                .for_each(|(d, s)| *d = if round { round_bf16(s.to_f32()) } else { s.to_f32() }),
        }
    }

    /// [`Values::convert_into`] of all values, in parallel.
    fn write_f32(&self, dst: &mut [f32], round: bool) {
        dst.par_chunks_mut(TASK_VALUES)
            .enumerate()
            .for_each(|(i, d)| self.convert_into(i * TASK_VALUES, d, round));
    }
}

/// Runs `f` on the values of `t` (made contiguous), a CPU tensor of f32, bf16 or f16.
fn with_values<R>(t: &Tensor, f: impl FnOnce(Values) -> Result<R>) -> Result<R> {
    let t = t.contiguous()?;
    let (storage, layout) = t.storage_and_layout();
    let (start, end) = layout
        .contiguous_offsets()
        .ok_or_else(|| candle_core::Error::Msg("CPU product input must be contiguous".into()))?;
    match &*storage {
        Storage::Cpu(CpuStorage::F32(v)) => f(Values::F32(&v[start..end])),
        Storage::Cpu(CpuStorage::BF16(v)) => f(Values::Bf16(&v[start..end])),
        Storage::Cpu(CpuStorage::F16(v)) => f(Values::F16(&v[start..end])),
        _ => candle_core::bail!(
            "CPU products take f32, bf16 or f16 CPU tensors, not {:?}",
            t.dtype()
        ),
    }
}

/// The f32 values of a small tensor (a bias, a norm's weights).
fn small_f32(t: &Tensor) -> Result<Vec<f32>> {
    t.flatten_all()?.to_dtype(DType::F32)?.to_vec1::<f32>()
}

thread_local! {
    /// Widened weights and rounded inputs, kept between products so that their pages are reused.
    static SCRATCH: RefCell<[Vec<f32>; 2]> = const { RefCell::new([Vec::new(), Vec::new()]) };
}

const WEIGHT_SLOT: usize = 0;
const INPUT_SLOT: usize = 1;

/// Frees this thread's scratch buffers (the model calls it when a forward pass ends).
pub(crate) fn release_scratch() {
    SCRATCH.with(|s| {
        if let Ok(mut s) = s.try_borrow_mut() {
            *s = [Vec::new(), Vec::new()];
        }
    });
}

/// Keeps freed memory in the process while a CPU forward pass runs, and hands it back when dropped.
///
/// Every product and candle op allocates its output afresh. glibc serves a block above its mmap
/// threshold (which grows with freed blocks, to 32 MiB at most) with new pages and hands freed heap
/// tops back to the kernel, so each such output is faulted in and zeroed by the kernel page by
/// page. With both thresholds raised for the pass, freed blocks are reused instead. On drop the
/// thresholds return to the 32 MiB / 64 MiB that glibc's own adjustment reaches, and `malloc_trim`
/// hands the memory kept back to the kernel.
pub(crate) struct HeapReuse(());

/// Open [`HeapReuse`] guards; the thresholds change when the first opens and the last closes.
static HEAP_REUSE_DEPTH: std::sync::Mutex<usize> = std::sync::Mutex::new(0);

impl HeapReuse {
    pub(crate) fn begin() -> HeapReuse {
        let mut depth = HEAP_REUSE_DEPTH.lock().unwrap_or_else(|e| e.into_inner());
        if *depth == 0 {
            set_heap_thresholds(1 << 30, i32::MAX);
        }
        *depth += 1;
        HeapReuse(())
    }
}

impl Drop for HeapReuse {
    fn drop(&mut self) {
        let mut depth = HEAP_REUSE_DEPTH.lock().unwrap_or_else(|e| e.into_inner());
        *depth -= 1;
        if *depth == 0 {
            set_heap_thresholds(32 << 20, 64 << 20);
            #[cfg(all(target_os = "linux", target_env = "gnu"))]
            // SAFETY: malloc_trim only returns free memory to the kernel.
            unsafe {
                libc::malloc_trim(0);
            }
        }
    }
}

/// glibc's mmap and trim thresholds (bytes); other allocators keep their own policy.
fn set_heap_thresholds(mmap: i32, trim: i32) {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only changes allocation policy; both values are in its accepted range.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, mmap);
        libc::mallopt(libc::M_TRIM_THRESHOLD, trim);
    }
    #[cfg(not(all(target_os = "linux", target_env = "gnu")))]
    let _ = (mmap, trim);
}

/// Runs `f` on the values as f32 (rounded to bf16 when `round`): the stored slice when it already
/// is that, else a copy in scratch slot `slot` (a fresh buffer when the slot is in use).
fn with_f32<R>(values: &Values, round: bool, slot: usize, f: impl FnOnce(&[f32]) -> R) -> R {
    if let (Values::F32(v), false) = (values, round) {
        return f(v);
    }
    let n = values.len();
    // The buffer leaves the cell while `f` runs, so that a product inside `f` finds its own slot.
    let mut buf = SCRATCH
        .with(|s| s.try_borrow_mut().map(|mut s| std::mem::take(&mut s[slot])))
        .unwrap_or_default();
    if buf.len() < n {
        buf.resize(n, 0.0);
    }
    values.write_f32(&mut buf[..n], round);
    let r = f(&buf[..n]);
    SCRATCH.with(|s| {
        if let Ok(mut s) = s.try_borrow_mut()
            && s[slot].capacity() < buf.capacity()
        {
            s[slot] = buf;
        }
    });
    r
}

/// `dst (+)= lhs·rhs` for f32 matrices given by pointers and strides (`dst` row-major with row
/// stride `dst_rs`; `accumulate` adds to what it holds), spread over rayon's threads.
///
/// # Safety
/// Every element the sizes and strides address lies inside its allocation, and `dst` overlaps
/// neither operand.
unsafe fn matmul(
    (m, n, k): (usize, usize, usize),
    dst: *mut f32,
    dst_rs: usize,
    accumulate: bool,
    (lhs, lhs_cs, lhs_rs): (*const f32, usize, usize),
    (rhs, rhs_cs, rhs_rs): (*const f32, usize, usize),
) {
    let parallelism = match rayon::current_num_threads() {
        0 | 1 => gemm::Parallelism::None,
        t => gemm::Parallelism::Rayon(t),
    };
    // SAFETY: as the caller promises.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst,
            1,
            dst_rs as isize,
            accumulate,
            lhs,
            lhs_cs as isize,
            lhs_rs as isize,
            rhs,
            rhs_cs as isize,
            rhs_rs as isize,
            1.0,
            1.0,
            false,
            false,
            false,
            parallelism,
        );
    }
}

/// What a product does to its f32 result before handing it on.
#[derive(Clone, Copy, Debug, Default)]
pub(crate) struct Epilogue {
    /// The exact (erf) GELU.
    pub gelu: bool,
    /// Round to bf16 (after the GELU).
    pub round: bool,
}

impl Epilogue {
    fn apply(self, out: &mut [f32]) {
        if self.gelu || self.round {
            out.par_chunks_mut(TASK_VALUES).for_each(|c| self.apply_serial(c));
        }
    }

    fn apply_serial(self, values: &mut [f32]) {
        if self.gelu {
            gelu_slice(values);
        }
        if self.round {
            round_slice(values);
        }
    }
}

/// `x·Wᵀ + b` over the last dim of `x` on the CPU, in f32: `x` (f32, bf16 or f16; rounded to bf16
/// first when `round_input`), `weight: [out, in]` (f32, bf16 or f16), `bias: [out]`. Returns f32.
pub(crate) fn linear(
    x: &Tensor,
    weight: &Tensor,
    bias: Option<&Tensor>,
    round_input: bool,
    epilogue: Epilogue,
) -> Result<Tensor> {
    let (n, k) = weight.dims2()?;
    let mut dims = x.dims().to_vec();
    if dims.last() != Some(&k) {
        candle_core::bail!(
            "linear: input {:?} does not fit weight {:?}",
            x.dims(),
            weight.dims()
        );
    }
    let rows = x.elem_count() / k.max(1);
    *dims.last_mut().expect("non-empty") = n;
    let mut out = match bias {
        Some(b) => {
            let b = small_f32(b)?;
            par_filled(rows * n, n * (TASK_VALUES / n.max(1)).max(1), |_, c| {
                write_rows(c, &b)
            })
        }
        None => zeroed(rows * n),
    };
    if rows > 0 && n > 0 && k > 0 {
        with_values(weight, |w| {
            if rows <= FEW_ROWS {
                match &w {
                    Values::Bf16(w) => return few_rows_product(x, round_input, w, &mut out),
                    Values::F32(w) => return few_rows_product(x, round_input, w, &mut out),
                    Values::F16(_) => {}
                }
            }
            with_f32(&w, false, WEIGHT_SLOT, |w| {
                with_values(x, |x| {
                    with_f32(&x, round_input, INPUT_SLOT, |x| {
                        // SAFETY: dst is `rows × n` row-major in `out`; lhs `rows × k` row-major in
                        // `x`; rhs element (kk, j) is `w[j·k + kk]`, inside the `n × k` weight.
                        unsafe {
                            matmul(
                                (rows, n, k),
                                out.as_mut_ptr(),
                                n,
                                bias.is_some(),
                                (x.as_ptr(), 1, k),
                                (w.as_ptr(), k, 1),
                            );
                        }
                    });
                    Ok(())
                })
            })
        })?;
    }
    epilogue.apply(&mut out);
    Tensor::from_vec(out, dims, &Device::Cpu)
}

/// Products with at most this many rows (the camera head's, one row per frame) read the weights
/// in place: widening them would move several times the bytes that the product itself reads.
const FEW_ROWS: usize = 8;

/// `out (rows × n) += x (rows × k, rounded to bf16 first when `round_input`) · weightsᵀ` with
/// `weights` `n × k`, in parallel over blocks of weight rows, each block's results written
/// transposed and then put in place.
fn few_rows_product<W: WeightValue + Sync>(
    x: &Tensor,
    round_input: bool,
    weights: &[W],
    out: &mut [f32],
) -> Result<()> {
    let k = x.dim(D::Minus1)?;
    let rows = x.elem_count() / k;
    let n = weights.len() / k;
    let block = (TASK_VALUES / k).max(1);
    let mut out_t = vec![0f32; n * rows];
    with_values(x, |x| {
        with_f32(&x, round_input, INPUT_SLOT, |x| {
            out_t
                .par_chunks_mut(block * rows)
                .zip(weights.par_chunks(block * k))
                .for_each(|(o, w)| rows_dot(x, rows, w, o));
        });
        Ok(())
    })?;
    for (j, col) in out_t.chunks_exact(rows).enumerate() {
        for (i, v) in col.iter().enumerate() {
            out[i * n + j] += v;
        }
    }
    Ok(())
}

/// A stride-1 convolution with padding `k/2` (odd square kernels) on the CPU, in f32:
/// `x: [N, C_in, H, W]` (rounded to bf16 first when `round_input`), `weight: [C_out, C_in, k, k]`,
/// `bias: [C_out]`. Returns f32 `[N, C_out, H, W]`.
///
/// candle convolves by im2col, a `k²·C_in × H·W` copy of the input (936 MB for the DPT heads' last
/// 3×3 convolution at 518×392). Here each tap is one matrix product over a shifted view of the
/// padded input: with each channel flattened at the padded width `W + 2p`, output pixel `(y, x)`
/// sits at `y·(W+2p) + x` and tap `(dy, dx)` reads the input at that index plus `dy·(W+2p) + dx`.
/// The products accumulate into rows of the padded width, which one pass then crops.
pub(crate) fn conv2d_same(
    x: &Tensor,
    weight: &Tensor,
    bias: Option<&Tensor>,
    round_input: bool,
    epilogue: Epilogue,
) -> Result<Tensor> {
    let (n, cin, h, w) = x.dims4()?;
    let (cout, wcin, k, kw) = weight.dims4()?;
    if wcin != cin || k != kw || k % 2 == 0 {
        candle_core::bail!(
            "conv2d_same: input {:?} does not fit weights {:?}",
            x.dims(),
            weight.dims()
        );
    }
    let bias = bias.map(small_f32).transpose()?;
    let p = k / 2;
    let (hp, wp) = (h + 2 * p, w + 2 * p);
    let (plane_in, plane_wide) = (hp * wp, h * wp);
    // Output indices [0, len) of a wide plane are the ones whose every tap stays inside the input.
    let len = plane_wide.saturating_sub(2 * p);
    let mut wide = par_filled(n * cout * plane_wide, plane_wide, |i, plane| {
        plane.fill(MaybeUninit::new(bias.as_ref().map_or(0.0, |b| b[i % cout])))
    });
    with_values(weight, |wv| {
        with_f32(&wv, false, WEIGHT_SLOT, |wt| {
            with_values(x, |xv| {
                // The padded input, rounded or widened on the way.
                let mut padded = zeroed(n * cin * plane_in);
                let rows: Vec<(usize, &mut [f32])> = padded
                    .chunks_exact_mut(wp)
                    .enumerate()
                    .filter(|(r, _)| (p..p + h).contains(&(r % hp)))
                    .collect();
                rows.into_par_iter().for_each(|(r, row)| {
                    let (plane, y) = (r / hp, r % hp - p);
                    xv.convert_into((plane * h + y) * w, &mut row[p..p + w], round_input);
                });
                for b in (0..n).filter(|_| len > 0 && cin > 0) {
                    let xb = &padded[b * cin * plane_in..(b + 1) * cin * plane_in];
                    let ob = &mut wide[b * cout * plane_wide..(b + 1) * cout * plane_wide];
                    for tap in 0..k * k {
                        let offset = (tap / k) * wp + tap % k;
                        // SAFETY: dst is `cout × len` with row stride `plane_wide` inside `ob`; lhs
                        // reads `w[co, ci, dy, dx]` (strides `cin·k²`, `k²`) inside the weights; rhs
                        // reads `xb[ci·plane_in + offset + q]` for `q < len`, and `offset + len ≤
                        // plane_in` because `offset ≤ 2p·wp + 2p`.
                        unsafe {
                            matmul(
                                (cout, len, cin),
                                ob.as_mut_ptr(),
                                plane_wide,
                                tap > 0 || bias.is_some(),
                                (wt[tap..].as_ptr(), k * k, cin * k * k),
                                (xb[offset..].as_ptr(), 1, plane_in),
                            );
                        }
                    }
                }
                Ok(())
            })
        })
    })?;
    let mut out = zeroed(n * cout * h * w);
    out.par_chunks_mut(h * w).enumerate().for_each(|(plane, o)| {
        for (y, row) in o.chunks_exact_mut(w.max(1)).enumerate() {
            row.copy_from_slice(&wide[plane * plane_wide + y * wp..][..w]);
        }
        epilogue.apply_serial(o);
    });
    drop(wide);
    Tensor::from_vec(out, (n, cout, h, w), &Device::Cpu)
}

/// The per-head LayerNorm of q or k: weight, bias, eps.
#[derive(Clone)]
pub(crate) struct HeadNorm {
    pub weight: Vec<f32>,
    pub bias: Vec<f32>,
    pub eps: f32,
}

impl HeadNorm {
    pub fn new(weight: &Tensor, bias: &Tensor, eps: f64) -> Result<HeadNorm> {
        Ok(HeadNorm {
            weight: small_f32(weight)?,
            bias: small_f32(bias)?,
            eps: eps as f32,
        })
    }

    /// candle's `layer_norm` on one vector: one-pass mean and variance in f32.
    fn apply(&self, v: &mut [f32]) {
        let n = v.len() as f32;
        let (sum, sum2) = v.iter().fold((0f32, 0f32), |(s, s2), &x| (s + x, s2 + x * x));
        let mean = sum / n;
        let inv_std = (sum2 / n - mean * mean + self.eps).sqrt().recip();
        for ((x, w), b) in v.iter_mut().zip(&self.weight).zip(&self.bias) {
            *x = (*x - mean) * inv_std * w + b;
        }
    }
}

/// The cos/sin tables of a 2D RoPE, `[N, hd/4]` each, for the y half and the x half of a head.
pub(crate) struct RopeTables<'a> {
    pub cos_y: &'a [f32],
    pub sin_y: &'a [f32],
    pub cos_x: &'a [f32],
    pub sin_x: &'a [f32],
}

/// candle's non-interleaved `rope` on one half-head `v` (length `2q`) with the row's tables.
#[inline(always)]
fn rotate_half(v: &mut [f32], cos: &[f32], sin: &[f32]) {
    let q = v.len() / 2;
    for i in 0..q {
        let (a, b) = (v[i], v[i + q]);
        v[i] = a * cos[i] - b * sin[i];
        v[i + q] = b * cos[i] + a * sin[i];
    }
}

/// Splits a fused qkv product `[B, N, 3·H·hd]` (f32) into q, k, v `[B·H, N, hd]`: q and k through
/// their per-head LayerNorms and the RoPE when given, all three rounded to bf16 when `round`.
pub(crate) fn split_heads(
    qkv: &Tensor,
    heads: usize,
    norms: Option<(&HeadNorm, &HeadNorm)>,
    rope: Option<RopeTables>,
    round: bool,
) -> Result<[Tensor; 3]> {
    let (b, n, c3) = qkv.dims3()?;
    let c = c3 / 3;
    let hd = c / heads;
    if let Some(r) = &rope
        && (r.cos_y.len() != n * (hd / 4) || !hd.is_multiple_of(4))
    {
        candle_core::bail!(
            "RoPE tables for {} values do not fit {n} tokens of head size {hd}",
            r.cos_y.len()
        );
    }
    with_values(qkv, |values| {
        let Values::F32(src) = values else {
            candle_core::bail!("split_heads takes f32");
        };
        let split = |part: usize| -> Result<Tensor> {
            let mut out = zeroed(b * heads * n * hd);
            out.par_chunks_mut(n * hd).enumerate().for_each(|(bh, dst)| {
                let (bi, h) = (bh / heads, bh % heads);
                for (t, row) in dst.chunks_exact_mut(hd).enumerate() {
                    let at = ((bi * n + t) * 3 + part) * c + h * hd;
                    row.copy_from_slice(&src[at..at + hd]);
                    if part < 2 {
                        if let Some((qn, kn)) = norms {
                            if part == 0 { qn } else { kn }.apply(row);
                        }
                        if let Some(r) = &rope {
                            let q = hd / 4;
                            let (y, x) = row.split_at_mut(hd / 2);
                            rotate_half(y, &r.cos_y[t * q..][..q], &r.sin_y[t * q..][..q]);
                            rotate_half(x, &r.cos_x[t * q..][..q], &r.sin_x[t * q..][..q]);
                        }
                    }
                    if round {
                        round_slice(row);
                    }
                }
            });
            Tensor::from_vec(out, (b * heads, n, hd), &Device::Cpu)
        };
        Ok([split(0)?, split(1)?, split(2)?])
    })
}

/// `[B·H, N, hd]` heads back to `[B, N, H·hd]` tokens, rounded to bf16 when `round`.
pub(crate) fn merge_heads(o: &Tensor, b: usize, round: bool) -> Result<Tensor> {
    let (bh, n, hd) = o.dims3()?;
    let heads = bh / b.max(1);
    let c = heads * hd;
    with_values(o, |values| {
        let Values::F32(src) = values else {
            candle_core::bail!("merge_heads takes f32");
        };
        let mut out = zeroed(b * n * c);
        out.par_chunks_mut(c).enumerate().for_each(|(row, dst)| {
            let (bi, t) = (row / n, row % n);
            for (h, d) in dst.chunks_exact_mut(hd).enumerate() {
                d.copy_from_slice(&src[((bi * heads + h) * n + t) * hd..][..hd]);
                if round {
                    round_slice(d);
                }
            }
        });
        Tensor::from_vec(out, (b, n, c), &Device::Cpu)
    })
}

/// `x + a·γ` over the last dim (the LayerScale residual), f32.
pub(crate) fn add_scaled(x: &Tensor, a: &Tensor, gamma: &Tensor) -> Result<Tensor> {
    if x.dims() != a.dims() {
        candle_core::bail!("residual {:?} and branch {:?} differ", x.dims(), a.dims());
    }
    let g = small_f32(gamma)?;
    let c = g.len();
    with_values(x, |xv| {
        with_values(a, |av| {
            let (Values::F32(xv), Values::F32(av)) = (xv, av) else {
                candle_core::bail!("add_scaled takes f32");
            };
            if c == 0 || xv.len() % c != 0 {
                candle_core::bail!("LayerScale of {c} values does not fit {:?}", x.dims());
            }
            let mut out = zeroed(xv.len());
            let rows = (TASK_VALUES / c).max(1) * c;
            out.par_chunks_mut(rows).enumerate().for_each(|(i, o)| {
                let (xs, as_) = (&xv[i * rows..][..o.len()], &av[i * rows..][..o.len()]);
                for ((o, x), a) in o
                    .chunks_exact_mut(c)
                    .zip(xs.chunks_exact(c))
                    .zip(as_.chunks_exact(c))
                {
                    for (((o, x), a), g) in o.iter_mut().zip(x).zip(a).zip(&g) {
                        *o = x + a * g;
                    }
                }
            });
            Tensor::from_vec(out, x.dims(), &Device::Cpu)
        })
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
        let f32 = |t: &Tensor| t.to_dtype(DType::F32).unwrap();
        crate::vggt::cpu_kernels::max_abs_diff(&f32(a), &f32(b))
    }

    #[test]
    fn rounding_is_candles_bf16_conversion() {
        let v = Tensor::randn(0f32, 10.0, 4096, &Device::Cpu).unwrap();
        let mut values = v.to_vec1::<f32>().unwrap();
        values.extend([
            0.0,
            -0.0,
            f32::INFINITY,
            f32::NEG_INFINITY,
            f32::MAX,
            1.0 + 1.0 / 256.0,
            1.0 + 3.0 / 256.0,
        ]);
        let reference = Tensor::from_slice(&values, values.len(), &Device::Cpu)
            .unwrap()
            .to_dtype(DType::BF16)
            .unwrap()
            .to_dtype(DType::F32)
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        for (v, r) in values.iter().zip(&reference) {
            assert_eq!(round_bf16(*v).to_bits(), r.to_bits(), "{v}");
        }
        assert!(round_bf16(f32::NAN).is_nan());
    }

    #[test]
    fn linear_equals_candles_product() {
        let dev = Device::Cpu;
        // 74 rows go through gemm, 3 rows (k not a multiple of the kernel's lanes) through the
        // few-rows product.
        for (rows, k) in [((2, 37), 48), ((1, 3), 50)] {
            let x = Tensor::randn(0f32, 1.0, (rows.0, rows.1, k), &dev).unwrap();
            let w = Tensor::randn(0f32, 0.2, (80, k), &dev).unwrap();
            let b = Tensor::randn(0f32, 1.0, 80, &dev).unwrap();
            let reference = x
                .broadcast_matmul(&w.t().unwrap())
                .unwrap()
                .broadcast_add(&b)
                .unwrap();
            let plain = linear(&x, &w, Some(&b), false, Epilogue::default()).unwrap();
            assert!(max_abs_diff(&plain, &reference) < 1e-5);
            // bf16 weights, the input rounded, GELU and rounding after: candle's bf16 ops widened.
            let (xb, wb) = (x.to_dtype(DType::BF16).unwrap(), w.to_dtype(DType::BF16).unwrap());
            let widened = |t: &Tensor| t.to_dtype(DType::F32).unwrap();
            let product = widened(&xb).broadcast_matmul(&widened(&wb).t().unwrap()).unwrap();
            let with_bias = linear(&xb, &wb, Some(&b), false, Epilogue::default()).unwrap();
            let d = max_abs_diff(&with_bias, &product.broadcast_add(&b).unwrap());
            assert!(d < 1e-5, "{d}");
            let reference = product.gelu_erf().unwrap().to_dtype(DType::BF16).unwrap();
            let epilogue = Epilogue {
                gelu: true,
                round: true,
            };
            for input in [&x, &xb] {
                let y = linear(input, &wb, None, true, epilogue).unwrap();
                assert_eq!(y.dtype(), DType::F32);
                // One bf16 step (2⁻⁸ relative) where the GELU approximations round apart.
                let d = max_abs_diff(&y, &reference);
                assert!(d < 2e-2, "{d}");
            }
        }
    }

    #[test]
    fn heads_split_normalise_rotate_and_merge_as_candles_ops() {
        let dev = Device::Cpu;
        let (b, n, heads, hd) = (2, 9, 3, 8);
        let qkv = Tensor::randn(0f32, 1.0, (b, n, 3 * heads * hd), &dev).unwrap();
        let w = Tensor::randn(1f32, 0.1, hd, &dev).unwrap();
        let bias = Tensor::randn(0f32, 0.1, hd, &dev).unwrap();
        let norm = HeadNorm::new(&w, &bias, 1e-5).unwrap();
        let table = |f: fn(f32) -> f32| -> Vec<f32> { (0..n * hd / 4).map(|i| f(i as f32 * 0.37)).collect() };
        let (cy, sy, cx, sx) = (
            table(f32::cos),
            table(f32::sin),
            table(|a| (a * 0.5).cos()),
            table(|a| (a * 0.5).sin()),
        );
        let rope = RopeTables {
            cos_y: &cy,
            sin_y: &sy,
            cos_x: &cx,
            sin_x: &sx,
        };
        let [q, k, v] = split_heads(&qkv, heads, Some((&norm, &norm)), Some(rope), false).unwrap();
        // Reference: candle's reshape, layer_norm and rope on each half.
        let parts = qkv
            .reshape((b, n, 3, heads, hd))
            .unwrap()
            .permute((2, 0, 3, 1, 4))
            .unwrap();
        let t = |a: &[f32]| Tensor::from_slice(a, (n, hd / 4), &dev).unwrap();
        let reference = |i: usize| -> Tensor {
            let p = parts.get(i).unwrap().contiguous().unwrap();
            if i == 2 {
                return p.reshape((b * heads, n, hd)).unwrap();
            }
            let p = candle_nn::ops::layer_norm(&p, &w, &bias, 1e-5).unwrap();
            let y = p.narrow(3, 0, hd / 2).unwrap().contiguous().unwrap();
            let x = p.narrow(3, hd / 2, hd / 2).unwrap().contiguous().unwrap();
            let y = candle_nn::rotary_emb::rope(&y, &t(&cy), &t(&sy)).unwrap();
            let x = candle_nn::rotary_emb::rope(&x, &t(&cx), &t(&sx)).unwrap();
            Tensor::cat(&[y, x], 3)
                .unwrap()
                .reshape((b * heads, n, hd))
                .unwrap()
        };
        for (i, got) in [&q, &k, &v].into_iter().enumerate() {
            let d = max_abs_diff(got, &reference(i));
            assert!(d < 1e-5, "part {i}: {d}");
        }
        let merged = merge_heads(&v, b, false).unwrap();
        let reference = v
            .reshape((b, heads, n, hd))
            .unwrap()
            .transpose(1, 2)
            .unwrap()
            .reshape((b, n, heads * hd))
            .unwrap();
        assert_eq!(max_abs_diff(&merged, &reference), 0.0);
    }

    #[test]
    fn shifted_convolution_matches_candle() {
        let dev = Device::Cpu;
        for &(n, cin, cout, h, w, k) in &[
            (2, 5, 7, 9, 13, 3),
            (1, 3, 4, 1, 1, 3),
            (1, 8, 3, 6, 5, 5),
            (1, 2, 2, 4, 4, 1),
        ] {
            let x = Tensor::randn(0f32, 1.0, (n, cin, h, w), &dev).unwrap();
            let wt = Tensor::randn(0f32, 1.0, (cout, cin, k, k), &dev).unwrap();
            let b = Tensor::randn(0f32, 1.0, cout, &dev).unwrap();
            let want = x.conv2d(&wt, k / 2, 1, 1, 1).unwrap();
            let want_biased = want.broadcast_add(&b.reshape((1, cout, 1, 1)).unwrap()).unwrap();
            // Sums of cin·k² unit-variance products, in a different order than candle's.
            let tolerance = 1e-6 * (cin * k * k) as f32;
            for (bias, want) in [(None, &want), (Some(&b), &want_biased)] {
                let ours = conv2d_same(&x, &wt, bias, false, Epilogue::default()).unwrap();
                assert_eq!(ours.dims(), want.dims());
                let diff = max_abs_diff(&ours, want);
                assert!(diff < tolerance, "{n}×{cin}→{cout} {h}×{w} k{k}: {diff:e}");
            }
            // bf16 weights and input, the output rounded: candle's f32 convolution of the widened
            // values, rounded.
            let narrow = |t: &Tensor| t.to_dtype(DType::BF16).unwrap();
            let widened = |t: &Tensor| narrow(t).to_dtype(DType::F32).unwrap();
            let want = widened(&x).conv2d(&widened(&wt), k / 2, 1, 1, 1).unwrap();
            let ours = conv2d_same(
                &x,
                &narrow(&wt),
                None,
                true,
                Epilogue {
                    gelu: false,
                    round: true,
                },
            )
            .unwrap();
            let diff = max_abs_diff(&ours, &narrow(&want));
            assert!(
                diff < tolerance + 0.02 * 8.0,
                "bf16 {n}×{cin}→{cout} {h}×{w} k{k}: {diff:e}"
            );
        }
    }

    #[test]
    fn scaled_residual() {
        let dev = Device::Cpu;
        let x = Tensor::randn(0f32, 1.0, (3, 5, 16), &dev).unwrap();
        let a = Tensor::randn(0f32, 1.0, (3, 5, 16), &dev).unwrap();
        let g = Tensor::randn(0f32, 1.0, 16, &dev).unwrap();
        let reference = (&x + a.broadcast_mul(&g).unwrap()).unwrap();
        assert!(max_abs_diff(&add_scaled(&x, &a, &g).unwrap(), &reference) < 1e-6);
    }
}
