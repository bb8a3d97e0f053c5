//! CPU kernels where candle's are slow: fused (flash) attention, softmax over the last dim (with a
//! scale folded in), GELU with erf and bilinear upsampling.
//!
//! candle computes `exp` and `erf` with one scalar libm call per element (softmax about 4 ns and
//! GELU about 7 ns per element on this project's 2-core machine, five to seven times these kernels);
//! in VGGT-1B's attention the softmax took as long as the two matrix products around it. The exp and
//! erf kernels use polynomial (exp, Cephes) and rational (erf, the one of Eigen and XLA)
//! approximations as straight-line arithmetic that the compiler vectorises, compiled for AVX2 when
//! the CPU has it. exp is within 3e-7 relative and erf within 5e-7 absolute of the exact values
//! (tests below); the softmax then matches candle's to 1e-7. Other devices and
//! dtypes take candle's own ops.

use candle_core::{CpuStorage, CustomOp1, CustomOp3, DType, InplaceOp1, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

/// `softmax(scale · x)` over the last dimension, in f32. On the CPU the result is computed in
/// the storage of `x` when `x` is a contiguous f32 tensor: pass a tensor nothing else reads (a
/// fresh matrix product).
pub(crate) fn softmax_last_dim(x: Tensor, scale: f32) -> Result<Tensor> {
    if x.device().is_cpu() && x.dtype() == DType::F32 && x.is_contiguous() {
        x.inplace_op1(&Softmax { scale })?;
        Ok(x)
    } else {
        candle_nn::ops::softmax_last_dim(&(x.to_dtype(DType::F32)? * scale as f64)?)
    }
}

/// `x · Φ(x) = x/2 · (1 + erf(x/√2))`, the exact (erf) GELU. Like [`softmax_last_dim`], computed
/// in the storage of a contiguous f32 CPU tensor.
pub(crate) fn gelu_erf(x: Tensor) -> Result<Tensor> {
    if x.device().is_cpu() && x.dtype() == DType::F32 && x.is_contiguous() {
        x.inplace_op1(&Gelu)?;
        Ok(x)
    } else {
        x.gelu_erf()
    }
}

/// Bilinear resize of `[N, C, H, W]` to `[N, C, h, w]` with `align_corners = true`, in f32 (the DPT
/// heads' upsampling; candle's CPU kernel recomputes the source indices for every value).
pub(crate) fn upsample_bilinear_align_corners(x: &Tensor, h: usize, w: usize) -> Result<Tensor> {
    if x.device().is_cpu() && x.dtype() == DType::F32 {
        x.contiguous()?.apply_op1_no_bwd(&Bilinear { h, w })
    } else {
        x.upsample_bilinear2d(h, w, true)
    }
}

struct Bilinear {
    h: usize,
    w: usize,
}

/// For each output coordinate: the two source indices and the weight of the second one, as
/// PyTorch's `align_corners` rule (`src = dst · (in − 1)/(out − 1)`).
fn bilinear_taps(input: usize, output: usize) -> Vec<(usize, usize, f32)> {
    let scale = if output > 1 {
        (input as f32 - 1.0) / (output as f32 - 1.0)
    } else {
        0.0
    };
    (0..output)
        .map(|o| {
            let src = scale * o as f32;
            let i0 = (src as usize).min(input - 1);
            let i1 = (i0 + 1).min(input - 1);
            (i0, i1, src - i0 as f32)
        })
        .collect()
}

impl CustomOp1 for Bilinear {
    fn name(&self) -> &'static str {
        "nvs-upsample-bilinear"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let CpuStorage::F32(x) = storage else {
            candle_core::bail!("bilinear kernel takes f32");
        };
        let Some((x0, _)) = layout.contiguous_offsets() else {
            candle_core::bail!("bilinear kernel input must be contiguous");
        };
        let (n, c, hi, wi) = layout.shape().dims4()?;
        let (ho, wo) = (self.h, self.w);
        if hi == 0 || wi == 0 {
            candle_core::bail!("cannot resize an empty image");
        }
        let rows = bilinear_taps(hi, ho);
        let cols = bilinear_taps(wi, wo);
        let mut out = super::cpu_products::zeroed(n * c * ho * wo);
        out.par_chunks_mut(ho * wo)
            .zip(x[x0..x0 + n * c * hi * wi].par_chunks(hi * wi))
            .for_each(|(dst, src)| {
                for (dst_row, &(r0, r1, fy)) in dst.chunks_exact_mut(wo).zip(&rows) {
                    let (a, b) = (&src[r0 * wi..(r0 + 1) * wi], &src[r1 * wi..(r1 + 1) * wi]);
                    for (d, &(c0, c1, fx)) in dst_row.iter_mut().zip(&cols) {
                        let top = (1.0 - fx) * a[c0] + fx * a[c1];
                        let bottom = (1.0 - fx) * b[c0] + fx * b[c1];
                        *d = (1.0 - fy) * top + fy * bottom;
                    }
                }
            });
        Ok((CpuStorage::F32(out), Shape::from((n, c, ho, wo))))
    }
}

/// Queries and keys per block of [`fused_attention`], chosen with `attention_speed` (layers.rs): a
/// block's scores (128 × 512 f32, 256 KiB) with its keys and values (128 KiB each at head size 64)
/// fill about one Zen L2 cache (512 KiB).
const ATTENTION_QUERY_BLOCK: usize = 128;
const ATTENTION_KEY_BLOCK: usize = 512;

/// `softmax(scale · q·kᵀ)·v` for `q: [H, N_q, d]` and `k, v: [H, N_k, d]`, f32 on the CPU, in one
/// pass per head and block of queries (flash attention): each block of keys is scored by one matrix
/// product, folded into the rows' running maximum and sum (the online softmax), and its values
/// multiplied into the output rows. No score matrix larger than one block is ever written, and the
/// blocks (not the heads) are what rayon spreads over the cores. Returns `None` for other devices
/// and dtypes, which take the blocked path of candle's matrix products.
pub(crate) fn fused_attention(q: &Tensor, k: &Tensor, v: &Tensor, scale: f32) -> Result<Option<Tensor>> {
    let cpu_f32 = |t: &Tensor| t.device().is_cpu() && t.dtype() == DType::F32;
    if !(cpu_f32(q) && cpu_f32(k) && cpu_f32(v)) {
        return Ok(None);
    }
    let (q, k, v) = (q.contiguous()?, k.contiguous()?, v.contiguous()?);
    Ok(Some(q.apply_op3_no_bwd(&k, &v, &FusedAttention { scale })?))
}

struct FusedAttention {
    scale: f32,
}

impl CustomOp3 for FusedAttention {
    fn name(&self) -> &'static str {
        "nvs-fused-attention"
    }

    fn cpu_fwd(
        &self,
        qs: &CpuStorage,
        ql: &Layout,
        ks: &CpuStorage,
        kl: &Layout,
        vs: &CpuStorage,
        vl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (CpuStorage::F32(q), CpuStorage::F32(k), CpuStorage::F32(v)) = (qs, ks, vs) else {
            candle_core::bail!("fused attention takes f32");
        };
        let (Some((q0, _)), Some((k0, _)), Some((v0, _))) = (
            ql.contiguous_offsets(),
            kl.contiguous_offsets(),
            vl.contiguous_offsets(),
        ) else {
            candle_core::bail!("fused attention inputs must be contiguous");
        };
        let (heads, n_q, d) = ql.shape().dims3()?;
        let (k_heads, n_k, k_d) = kl.shape().dims3()?;
        if (k_heads, k_d) != (heads, d) || vl.dims() != kl.dims() || n_k == 0 || d == 0 {
            candle_core::bail!(
                "fused attention: q {:?}, k {:?} and v {:?} do not fit",
                ql.dims(),
                kl.dims(),
                vl.dims()
            );
        }
        let mut out = super::cpu_products::zeroed(heads * n_q * d);
        if n_q == 0 {
            return Ok((CpuStorage::F32(out), Shape::from((heads, n_q, d))));
        }
        let blocks_per_head = n_q.div_ceil(ATTENTION_QUERY_BLOCK);
        // Blocks of whole rows, each inside one head.
        let mut blocks: Vec<(usize, usize, &mut [f32])> = Vec::with_capacity(heads * blocks_per_head);
        for (head, out_head) in out.chunks_mut(n_q * d).enumerate() {
            for (b, o) in out_head.chunks_mut(ATTENTION_QUERY_BLOCK * d).enumerate() {
                blocks.push((head, b * ATTENTION_QUERY_BLOCK, o));
            }
        }
        let (q, k, v) = (
            &q[q0..q0 + heads * n_q * d],
            &k[k0..k0 + heads * n_k * d],
            &v[v0..v0 + heads * n_k * d],
        );
        blocks.into_par_iter().for_each(|(head, first, o)| {
            let rows = o.len() / d;
            let q_rows = &q[(head * n_q + first) * d..][..rows * d];
            let keys = &k[head * n_k * d..][..n_k * d];
            let values = &v[head * n_k * d..][..n_k * d];
            let mut scores = vec![0f32; rows * ATTENTION_KEY_BLOCK];
            let mut maxes = vec![f32::NEG_INFINITY; rows];
            let mut sums = vec![0f32; rows];
            for start in (0..n_k).step_by(ATTENTION_KEY_BLOCK) {
                let len = ATTENTION_KEY_BLOCK.min(n_k - start);
                // SAFETY: scores is `rows × len` with row stride ATTENTION_KEY_BLOCK ≥ len; lhs reads
                // q_rows (rows × d, row-major); rhs reads keysᵀ, element (c, j) = keys[(start + j)·d + c]
                // with j < len ≤ n_k − start.
                unsafe {
                    gemm::gemm(
                        rows,
                        len,
                        d,
                        scores.as_mut_ptr(),
                        1,
                        ATTENTION_KEY_BLOCK as isize,
                        false,
                        q_rows.as_ptr(),
                        1,
                        d as isize,
                        keys[start * d..].as_ptr(),
                        d as isize,
                        1,
                        0.0,
                        self.scale,
                        false,
                        false,
                        false,
                        gemm::Parallelism::None,
                    );
                }
                online_softmax_block(&mut scores, ATTENTION_KEY_BLOCK, len, &mut maxes, &mut sums, o, d);
                // SAFETY: o is `rows × d` row-major; lhs reads the block's weights (rows × len, row
                // stride ATTENTION_KEY_BLOCK); rhs reads values rows start..start + len.
                unsafe {
                    gemm::gemm(
                        rows,
                        d,
                        len,
                        o.as_mut_ptr(),
                        1,
                        d as isize,
                        true,
                        scores.as_ptr(),
                        1,
                        ATTENTION_KEY_BLOCK as isize,
                        values[start * d..].as_ptr(),
                        1,
                        d as isize,
                        1.0,
                        1.0,
                        false,
                        false,
                        false,
                        gemm::Parallelism::None,
                    );
                }
            }
            for (row, &sum) in o.chunks_exact_mut(d).zip(&sums) {
                let inv = 1.0 / sum;
                row.iter_mut().for_each(|x| *x *= inv);
            }
        });
        Ok((CpuStorage::F32(out), Shape::from((heads, n_q, d))))
    }
}

/// Values handed to one rayon task at a time (whole rows for the softmax).
const TASK_VALUES: usize = 1 << 16;

/// The contiguous f32 values of an in-place op's tensor.
fn values_mut<'a>(storage: &'a mut CpuStorage, layout: &Layout) -> Result<&'a mut [f32]> {
    let (start, end) = layout
        .contiguous_offsets()
        .ok_or_else(|| candle_core::Error::Msg("kernel input must be contiguous".into()))?;
    match storage {
        CpuStorage::F32(values) => Ok(&mut values[start..end]),
        _ => candle_core::bail!("kernel takes f32"),
    }
}

struct Softmax {
    scale: f32,
}

impl InplaceOp1 for Softmax {
    fn name(&self) -> &'static str {
        "nvs-softmax-last-dim"
    }

    fn cpu_fwd(&self, storage: &mut CpuStorage, layout: &Layout) -> Result<()> {
        let row = layout.dims().last().copied().unwrap_or(1).max(1);
        let rows_per_task = (TASK_VALUES / row).max(1);
        values_mut(storage, layout)?
            .par_chunks_mut(rows_per_task * row)
            .for_each(|rows| softmax_rows(rows, row, self.scale));
        Ok(())
    }
}

struct Gelu;

impl InplaceOp1 for Gelu {
    fn name(&self) -> &'static str {
        "nvs-gelu-erf"
    }

    fn cpu_fwd(&self, storage: &mut CpuStorage, layout: &Layout) -> Result<()> {
        values_mut(storage, layout)?
            .par_chunks_mut(TASK_VALUES)
            .for_each(gelu_in_place);
        Ok(())
    }
}

/// Runs `body` compiled for AVX2 + FMA when the CPU has them, else for the baseline target.
macro_rules! dispatch {
    ($generic:ident, $avx2:ident, ($($arg:ident: $ty:ty),*)) => {
        fn $generic($($arg: $ty),*) {
            #[cfg(target_arch = "x86_64")]
            if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
                // SAFETY: the CPU supports the features `$avx2` is compiled with.
                return unsafe { $avx2($($arg),*) };
            }
            body::$generic($($arg),*)
        }

        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = "avx2,fma")]
        unsafe fn $avx2($($arg: $ty),*) {
            body::$generic($($arg),*)
        }
    };
}

dispatch!(softmax_rows, softmax_rows_avx2, (values: &mut [f32], row: usize, scale: f32));
dispatch!(
    online_softmax_block,
    online_softmax_block_avx2,
    (
        scores: &mut [f32],
        stride: usize,
        len: usize,
        maxes: &mut [f32],
        sums: &mut [f32],
        out: &mut [f32],
        d: usize
    )
);
dispatch!(gelu_in_place, gelu_in_place_avx2, (values: &mut [f32]));
dispatch!(
    rows_dot_bf16,
    rows_dot_bf16_avx2,
    (x: &[f32], rows: usize, weights: &[half::bf16], out_t: &mut [f32])
);
dispatch!(
    rows_dot_f32,
    rows_dot_f32_avx2,
    (x: &[f32], rows: usize, weights: &[f32], out_t: &mut [f32])
);

/// `out_t[j·rows + i] += x_i · w_j` for the rows `x_i` of `x` (`rows × k`) and the rows `w_j` of
/// `weights` (`n × k`, bf16 or f32; `out_t` is `n × rows`): a product with few rows, computed
/// straight from the stored weights, which are read once and never widened into a copy.
pub(crate) fn rows_dot<W: WeightValue>(x: &[f32], rows: usize, weights: &[W], out_t: &mut [f32]) {
    W::rows_dot(x, rows, weights, out_t)
}

/// Weight dtypes [`rows_dot`] reads directly.
pub(crate) trait WeightValue: Sized {
    fn rows_dot(x: &[f32], rows: usize, weights: &[Self], out_t: &mut [f32]);
}

impl WeightValue for half::bf16 {
    fn rows_dot(x: &[f32], rows: usize, weights: &[Self], out_t: &mut [f32]) {
        rows_dot_bf16(x, rows, weights, out_t)
    }
}

impl WeightValue for f32 {
    fn rows_dot(x: &[f32], rows: usize, weights: &[Self], out_t: &mut [f32]) {
        rows_dot_f32(x, rows, weights, out_t)
    }
}

/// The exact (erf) GELU of each value, in place.
pub(crate) fn gelu_slice(values: &mut [f32]) {
    gelu_in_place(values)
}

/// The kernels, inlined into each dispatch target so they are compiled for its features.
mod body {
    /// Lanes of the manual reductions: independent accumulators the compiler keeps in one register.
    const LANES: usize = 8;

    /// The largest value of `r` (−∞ when empty; NaN compares as smaller).
    #[inline(always)]
    fn row_max(r: &[f32]) -> f32 {
        let mut maxes = [f32::NEG_INFINITY; LANES];
        let mut chunks = r.chunks_exact(LANES);
        for c in &mut chunks {
            for (m, &v) in maxes.iter_mut().zip(c) {
                *m = if v > *m { v } else { *m };
            }
        }
        let mut max = chunks
            .remainder()
            .iter()
            .fold(f32::NEG_INFINITY, |m, &v| if v > m { v } else { m });
        for m in maxes {
            max = if m > max { m } else { max };
        }
        max
    }

    /// Replaces each value `v` of `r` by `e^(v·scale − shift)` and returns their sum.
    #[inline(always)]
    fn exp_in_place_sum(r: &mut [f32], scale: f32, shift: f32) -> f32 {
        let mut sums = [0f32; LANES];
        let mut chunks = r.chunks_exact_mut(LANES);
        for c in &mut chunks {
            for (s, v) in sums.iter_mut().zip(c.iter_mut()) {
                *v = exp(*v * scale - shift);
                *s += *v;
            }
        }
        let mut sum: f32 = sums.iter().sum();
        for v in chunks.into_remainder() {
            *v = exp(*v * scale - shift);
            sum += *v;
        }
        sum
    }

    #[inline(always)]
    pub fn softmax_rows(values: &mut [f32], row: usize, scale: f32) {
        for r in values.chunks_exact_mut(row) {
            let max = row_max(r);
            if !max.is_finite() {
                // A row of −∞ (or with NaN/+∞) has no defined softmax; candle gives NaN too.
                r.fill(f32::NAN);
                continue;
            }
            let inv = 1.0 / exp_in_place_sum(r, scale, max * scale);
            for v in r.iter_mut() {
                *v *= inv;
            }
        }
    }

    /// One key block of the online softmax: each row of `scores` (`len` of every `stride` values)
    /// becomes `e^(s − m')` with `m'` the row's new running maximum; the running sum and the output
    /// row (`d` values of `out`) are rescaled by `e^(m − m')` and the block's weights added to the sum.
    #[inline(always)]
    pub fn online_softmax_block(
        scores: &mut [f32],
        stride: usize,
        len: usize,
        maxes: &mut [f32],
        sums: &mut [f32],
        out: &mut [f32],
        d: usize,
    ) {
        for (r, (m, sum)) in maxes.iter_mut().zip(sums.iter_mut()).enumerate() {
            let row = &mut scores[r * stride..r * stride + len];
            let block_max = row_max(row);
            if !block_max.is_finite() || !sum.is_finite() {
                // NaN or ±∞ scores have no defined softmax: the row comes out NaN, as candle's does.
                *sum = f32::NAN;
                row.fill(f32::NAN);
                continue;
            }
            let new_max = if block_max > *m { block_max } else { *m };
            let block_sum = exp_in_place_sum(row, 1.0, new_max);
            if new_max > *m && *m > f32::NEG_INFINITY {
                let correction = exp(*m - new_max);
                *sum *= correction;
                out[r * d..(r + 1) * d].iter_mut().for_each(|x| *x *= correction);
            }
            *m = new_max;
            *sum += block_sum;
        }
    }

    #[inline(always)]
    pub fn rows_dot_bf16(x: &[f32], rows: usize, weights: &[half::bf16], out_t: &mut [f32]) {
        // bf16 → f32 is exact: the bits move to the top half.
        rows_dot(x, rows, weights, out_t, |w| {
            f32::from_bits(u32::from(w.to_bits()) << 16)
        })
    }

    #[inline(always)]
    pub fn rows_dot_f32(x: &[f32], rows: usize, weights: &[f32], out_t: &mut [f32]) {
        rows_dot(x, rows, weights, out_t, |w| w)
    }

    /// See [`super::rows_dot`].
    #[inline(always)]
    fn rows_dot<W: Copy>(x: &[f32], rows: usize, weights: &[W], out_t: &mut [f32], widen: impl Fn(W) -> f32) {
        let k = x.len() / rows.max(1);
        if k == 0 || rows == 0 {
            return;
        }
        for (w, out) in weights.chunks_exact(k).zip(out_t.chunks_exact_mut(rows)) {
            for (x, o) in x.chunks_exact(k).zip(out.iter_mut()) {
                let mut sums = [0f32; LANES];
                let mut wc = w.chunks_exact(LANES);
                let mut xc = x.chunks_exact(LANES);
                for (wl, xl) in (&mut wc).zip(&mut xc) {
                    for ((s, &wv), &xv) in sums.iter_mut().zip(wl).zip(xl) {
                        *s += widen(wv) * xv;
                    }
                }
                let mut sum: f32 = sums.iter().sum();
                for (&wv, &xv) in wc.remainder().iter().zip(xc.remainder()) {
                    sum += widen(wv) * xv;
                }
                *o += sum;
            }
        }
    }

    #[inline(always)]
    pub fn gelu_in_place(values: &mut [f32]) {
        for v in values.iter_mut() {
            *v = 0.5 * *v * (1.0 + erf(*v * std::f32::consts::FRAC_1_SQRT_2));
        }
    }

    /// `e^x`: `2^n · e^r` with `n = round(x·log₂e)` and the Cephes polynomial for `e^r`, `|r| ≤ ln2/2`.
    #[inline(always)]
    pub fn exp(x: f32) -> f32 {
        // Below −87.3 the result would be subnormal: clamp (softmax terms that small are 0 anyway).
        let x = x.clamp(-87.3, 88.0);
        // Adding 1.5·2²³ rounds x·log₂e to an integer n held in the low mantissa bits (this keeps
        // the float→int step in vector registers).
        const ROUND: f32 = 12_582_912.0;
        let shifted = x * std::f32::consts::LOG2_E + ROUND;
        let n = shifted - ROUND;
        // ln 2 split in two so `n·ln2` is exact in the first part.
        let r = x - n * 0.693_359_4 + n * 2.121_944_4e-4;
        let mut p = 1.987_569_1e-4;
        p = p * r + 1.398_199_9e-3;
        p = p * r + 8.333_452e-3;
        p = p * r + 4.166_579_6e-2;
        p = p * r + 1.666_666_5e-1;
        p = p * r + 0.5;
        let e_r = p * r * r + r + 1.0;
        let two_n = (shifted.to_bits().wrapping_sub(ROUND.to_bits()).wrapping_add(127)) << 23;
        e_r * f32::from_bits(two_n)
    }

    /// `erf(x)`: odd degree-13 over even degree-8 rational approximation on [−4, 4] (Eigen's
    /// `generic_fast_erf_float`); beyond ±4, erf is ±1 in f32.
    #[inline(always)]
    pub fn erf(x: f32) -> f32 {
        let x = x.clamp(-4.0, 4.0);
        let x2 = x * x;
        let mut p = -2.726_142_3e-10;
        p = p * x2 + 2.770_681_4e-8;
        p = p * x2 - 2.101_024e-6;
        p = p * x2 - 5.692_506_4e-5;
        p = p * x2 - 7.349_906_3e-4;
        p = p * x2 - 2.954_6e-3;
        p = p * x2 - 1.609_603_3e-2;
        let mut q = -1.456_607_2e-5;
        q = q * x2 - 2.133_740_6e-4;
        q = q * x2 - 1.682_827e-3;
        q = q * x2 - 7.373_329_2e-3;
        q = q * x2 - 1.426_474e-2;
        x * p / q
    }
}

/// The largest absolute difference of two f32 tensors of one shape (the kernels' tests).
#[cfg(test)]
pub(crate) fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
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

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn exp_and_erf_match_libm() {
        let mut worst_exp = 0f64;
        let mut worst_erf = 0f64;
        for i in -200_000..=200_000 {
            let x = i as f32 * 4.3e-4; // [−86, 86]
            let want = (x as f64).exp();
            let got = body::exp(x) as f64;
            worst_exp = worst_exp.max(((got - want) / want).abs());
            let x = i as f32 * 5e-5; // [−10, 10]
            let want = libm_erf(x as f64);
            worst_erf = worst_erf.max((body::erf(x) as f64 - want).abs());
        }
        assert!(worst_exp < 3e-7, "exp relative error {worst_exp:e}");
        assert!(worst_erf < 5e-7, "erf absolute error {worst_erf:e}");
    }

    /// erf in f64 by its Taylor series (|x| < 3) and the continued fraction of erfc beyond.
    fn libm_erf(x: f64) -> f64 {
        let a = x.abs();
        let v = if a < 3.0 {
            let mut term = a;
            let mut sum = a;
            for n in 1..200 {
                term *= -a * a / n as f64;
                sum += term / (2 * n + 1) as f64;
            }
            sum * 2.0 / std::f64::consts::PI.sqrt()
        } else {
            // erfc(a) = exp(−a²)/√π · 1/(a + 1/2/(a + 1/(a + 3/2/(a + …))))
            let mut f = a;
            for k in (1..60).rev() {
                f = a + (k as f64 / 2.0) / f;
            }
            1.0 - (-a * a).exp() / std::f64::consts::PI.sqrt() / f
        };
        v.copysign(x)
    }

    #[test]
    fn softmax_and_gelu_match_candle() {
        let dev = Device::Cpu;
        // Rows longer and shorter than the 8 lanes, and a non-contiguous input.
        for &(rows, len) in &[(37, 1041), (5, 3), (300, 64)] {
            let x = (Tensor::randn(0f32, 4.0, (rows, len), &dev).unwrap() - 2.0).unwrap();
            let scale = 0.125f32;
            let ours = softmax_last_dim(x.copy().unwrap(), scale).unwrap();
            let want = candle_nn::ops::softmax_last_dim(&(&x * scale as f64).unwrap()).unwrap();
            let diff = max_abs_diff(&ours, &want);
            assert!(diff < 1e-7, "softmax {rows}×{len}: {diff:e}");
            let sums = ours.sum(1).unwrap().to_vec1::<f32>().unwrap();
            assert!(sums.iter().all(|s| (s - 1.0).abs() < 1e-5));
            let g = gelu_erf(x.t().unwrap().contiguous().unwrap()).unwrap();
            let diff = max_abs_diff(&g, &x.t().unwrap().gelu_erf().unwrap());
            assert!(diff < 2e-6, "gelu {rows}×{len}: {diff:e}");
        }
        let bad = Tensor::new(&[[f32::NEG_INFINITY, f32::NEG_INFINITY], [0.0, 1.0]], &dev).unwrap();
        let s = softmax_last_dim(bad, 1.0).unwrap().to_vec2::<f32>().unwrap();
        assert!(s[0].iter().all(|v| v.is_nan()));
        assert!((s[1][1] - 1.0 / (1.0 + (-1f32).exp())).abs() < 1e-6);
    }

    #[test]
    fn bilinear_upsampling_matches_candle() {
        let dev = Device::Cpu;
        let x = Tensor::randn(0f32, 1.0, (2, 3, 7, 5), &dev).unwrap();
        for &(h, w) in &[(14, 10), (29, 37), (7, 5), (3, 2), (1, 1)] {
            let ours = upsample_bilinear_align_corners(&x, h, w).unwrap();
            let want = x.upsample_bilinear2d(h, w, true).unwrap();
            let diff = max_abs_diff(&ours, &want);
            // Values of a few units: a few ulps apart from candle's order of operations.
            assert!(diff < 5e-6, "{h}×{w}: {diff:e}");
        }
    }
}
