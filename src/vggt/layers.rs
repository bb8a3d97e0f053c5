//! Transformer building blocks shared by DINO, the aggregator and the camera head: Linear, LayerNorm,
//! pre-norm Blocks with optional qk-norm and 2D RoPE, and attention computed in query blocks.
//!
//! Precision follows PyTorch autocast: matrix products run in the weights' dtype (bf16 or f32),
//! while LayerNorm, RoPE, softmax and the residual stream stay f32. On the CPU the activations are
//! f32 tensors whose values are rounded to bf16 where autocast hands on bf16 ([`cpu_products`]).

use candle_core::{D, DType, Device, Result, Tensor};
use candle_nn::VarBuilder;

use super::cpu_kernels::{fused_attention, gelu_erf, softmax_last_dim};
use super::cpu_products::{self, Epilogue, HeadNorm, RopeTables};

/// Upper bound on the bytes of one block of attention scores (f32), so no `N×N` matrix over all
/// frames is ever held: heads, or one head's queries, are processed in blocks that fit. Small
/// enough that the softmax pass over a block stays in the last-level cache.
pub(crate) const SCORE_BLOCK_BYTES: usize = 4 << 20;
/// Token-wise parts (LayerNorm, qkv, MLP) run on at most this many tokens at a time.
pub(crate) const TOKEN_CHUNK: usize = 8192;

/// Reads weights with a per-tensor dtype: `heavy` for matrices, f32 for the small parameters.
#[derive(Clone)]
pub(crate) struct Weights<'a> {
    pub vb: VarBuilder<'a>,
    pub heavy: DType,
}

impl<'a> Weights<'a> {
    pub fn pp(&self, name: impl ToString) -> Weights<'a> {
        Weights {
            vb: self.vb.pp(name),
            heavy: self.heavy,
        }
    }

    /// The same loader with every tensor in f32 (parts the references keep in f32).
    pub fn f32(&self) -> Weights<'a> {
        Weights {
            vb: self.vb.clone(),
            heavy: DType::F32,
        }
    }

    pub fn get(&self, shape: &[usize], name: &str, dtype: DType) -> Result<Tensor> {
        self.vb
            .get_with_hints_dtype(shape, name, Default::default(), dtype)
    }

    pub fn small(&self, shape: &[usize], name: &str) -> Result<Tensor> {
        self.get(shape, name, DType::F32)
    }

    pub fn heavy(&self, shape: &[usize], name: &str) -> Result<Tensor> {
        self.get(shape, name, self.heavy)
    }

    pub fn device(&self) -> &Device {
        self.vb.device()
    }
}

/// `y = x·Wᵀ + b` in the weight's dtype.
#[derive(Clone)]
pub(crate) struct Linear {
    weight: Tensor,
    bias: Option<Tensor>,
}

impl Linear {
    pub fn new(weight: Tensor, bias: Option<Tensor>) -> Linear {
        Linear { weight, bias }
    }

    pub fn load(w: &Weights, in_dim: usize, out_dim: usize, bias: bool) -> Result<Linear> {
        let weight = w.heavy(&[out_dim, in_dim], "weight")?;
        let bias = if bias {
            Some(w.heavy(&[out_dim], "bias")?)
        } else {
            None
        };
        Ok(Linear { weight, bias })
    }

    pub fn dtype(&self) -> DType {
        self.weight.dtype()
    }

    /// On the CPU the result is f32, rounded to bf16 for bf16 weights (the input too, as autocast
    /// rounds it); elsewhere it has the weights' dtype.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        if x.device().is_cpu() {
            return self.forward_cpu(x, self.rounds_to_bf16(), false);
        }
        product(
            &x.to_dtype(self.weight.dtype())?,
            &self.weight,
            self.bias.as_ref(),
        )
    }

    /// Whether the CPU path rounds this product's input and output to bf16 (bf16 weights).
    pub fn rounds_to_bf16(&self) -> bool {
        self.weight.dtype() == DType::BF16
    }

    /// The CPU product in f32: the input rounded to bf16 first when `round_input` (pass false for
    /// an input that already is), the GELU after it when `gelu`, the result rounded to bf16 for bf16
    /// weights.
    pub fn forward_cpu(&self, x: &Tensor, round_input: bool, gelu: bool) -> Result<Tensor> {
        let epilogue = Epilogue {
            gelu,
            round: self.rounds_to_bf16(),
        };
        cpu_products::linear(x, &self.weight, self.bias.as_ref(), round_input, epilogue)
    }
}

/// `x·Wᵀ + b` over the last dim of `x`, all in one dtype.
fn product(x: &Tensor, weight: &Tensor, bias: Option<&Tensor>) -> Result<Tensor> {
    let dims = x.dims().to_vec();
    let in_dim = *dims.last().expect("linear input has at least one dim");
    let rows = x.elem_count() / in_dim;
    let y = x.reshape((rows, in_dim))?.matmul(&weight.t()?)?;
    let y = match bias {
        Some(b) => y.broadcast_add(b)?,
        None => y,
    };
    let mut out_dims = dims;
    *out_dims.last_mut().expect("non-empty") = weight.dim(0)?;
    y.reshape(out_dims)
}

/// LayerNorm over the last dim, computed in f32 (affine or not).
#[derive(Clone)]
pub(crate) struct LayerNorm {
    weight: Tensor,
    bias: Tensor,
    eps: f64,
}

impl LayerNorm {
    pub fn load(w: &Weights, dim: usize, eps: f64) -> Result<LayerNorm> {
        Ok(LayerNorm {
            weight: w.small(&[dim], "weight")?,
            bias: w.small(&[dim], "bias")?,
            eps,
        })
    }

    pub fn no_affine(dim: usize, eps: f64, device: &Device) -> Result<LayerNorm> {
        Ok(LayerNorm {
            weight: Tensor::ones(dim, DType::F32, device)?,
            bias: Tensor::zeros(dim, DType::F32, device)?,
            eps,
        })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let x = x.to_dtype(DType::F32)?.contiguous()?;
        candle_nn::ops::layer_norm(&x, &self.weight, &self.bias, self.eps as f32)
    }

    /// The same norm for one head's vectors inside [`cpu_products::split_heads`].
    fn head_norm(&self) -> Result<HeadNorm> {
        HeadNorm::new(&self.weight, &self.bias, self.eps)
    }
}

/// Cos/sin tables of the 2D RoPE for one token sequence: `[N, head_dim/4]` for the y half and the
/// x half of each head (rotate-half layout, so candle's non-interleaved `rope` applies per half).
pub(crate) struct Rope2d {
    cos_y: Tensor,
    sin_y: Tensor,
    cos_x: Tensor,
    sin_x: Tensor,
    /// The four tables' values (cos y, sin y, cos x, sin x), for the CPU path.
    values: [Vec<f32>; 4],
}

impl Rope2d {
    /// Tables for `positions` (y, x) per token, base `freq`, head dim `head_dim`.
    pub fn new(positions: &[(u32, u32)], head_dim: usize, freq: f64, device: &Device) -> Result<Rope2d> {
        let quarter = head_dim / 4;
        let half = (head_dim / 2) as f32;
        // As the reference: f32 inverse frequencies base^(−2k/half), angles in f32.
        let inv_freq: Vec<f32> = (0..quarter)
            .map(|k| 1.0 / (freq as f32).powf((2 * k) as f32 / half))
            .collect();
        let table = |pick: &dyn Fn(&(u32, u32)) -> u32, f: fn(f32) -> f32| -> Vec<f32> {
            positions
                .iter()
                .flat_map(|p| {
                    let pos = pick(p) as f32;
                    inv_freq.iter().map(move |w| f(pos * w))
                })
                .collect()
        };
        let values = [
            table(&|p| p.0, f32::cos),
            table(&|p| p.0, f32::sin),
            table(&|p| p.1, f32::cos),
            table(&|p| p.1, f32::sin),
        ];
        let tensor = |v: &Vec<f32>| Tensor::from_slice(v, (positions.len(), quarter), device);
        Ok(Rope2d {
            cos_y: tensor(&values[0])?,
            sin_y: tensor(&values[1])?,
            cos_x: tensor(&values[2])?,
            sin_x: tensor(&values[3])?,
            values,
        })
    }

    fn tables(&self) -> RopeTables<'_> {
        let [cos_y, sin_y, cos_x, sin_x] = &self.values;
        RopeTables {
            cos_y,
            sin_y,
            cos_x,
            sin_x,
        }
    }

    /// Rotates `t` of shape `[B, H, N, head_dim]` (f32): dims `0..hd/2` by y, `hd/2..` by x.
    pub fn apply(&self, t: &Tensor) -> Result<Tensor> {
        let hd = t.dim(D::Minus1)?;
        let y = t.narrow(D::Minus1, 0, hd / 2)?.contiguous()?;
        let x = t.narrow(D::Minus1, hd / 2, hd / 2)?.contiguous()?;
        let y = candle_nn::rotary_emb::rope(&y, &self.cos_y, &self.sin_y)?;
        let x = candle_nn::rotary_emb::rope(&x, &self.cos_x, &self.sin_x)?;
        Tensor::cat(&[y, x], D::Minus1)
    }
}

/// Softmax attention `softmax(q·kᵀ/√d)·v` for `[B, H, N, d]` inputs, computed in f32 whatever the
/// input dtype; the output has the input dtype. On the CPU one fused pass
/// ([`fused_attention`]); elsewhere in blocks of queries so that the score matrix held at once stays
/// under [`SCORE_BLOCK_BYTES`].
pub(crate) fn attention(q: &Tensor, k: &Tensor, v: &Tensor) -> Result<Tensor> {
    let (b, h, n_q, d) = q.dims4()?;
    let n_k = k.dim(2)?;
    let scale = 1.0 / (d as f32).sqrt();
    // Lower-precision inputs are widened once here: each block's product would otherwise widen the
    // whole of q, k and v again (see `Linear::forward_f32`).
    let dtype = q.dtype();
    let widen = |t: &Tensor| t.to_dtype(DType::F32);
    let heads = b * h;
    let (q, k, v) = (
        widen(q)?.reshape((heads, n_q, d))?,
        widen(k)?.reshape((heads, n_k, d))?,
        widen(v)?.reshape((heads, n_k, d))?,
    );
    let out = match fused_attention(&q, &k, &v, scale)? {
        Some(out) => out,
        None => attention_in_blocks(&q, &k, &v, scale, SCORE_BLOCK_BYTES)?,
    };
    out.reshape((b, h, n_q, d))?.to_dtype(dtype)
}

/// The attention of `[heads, N, d]` f32 inputs by candle's matrix products, in blocks whose scores
/// take at most `max_block_bytes`.
fn attention_in_blocks(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    scale: f32,
    max_block_bytes: usize,
) -> Result<Tensor> {
    let (heads, n_q, _) = q.dims3()?;
    let n_k = k.dim(1)?;
    // Whole heads per block while they fit, else blocks of one head's queries: each matrix
    // product then has many rows and reuses its packed keys.
    let per_head = n_q * n_k * 4;
    let heads_per_block = (max_block_bytes / per_head.max(1)).clamp(1, heads);
    let queries_per_block = if per_head <= max_block_bytes {
        n_q
    } else {
        (max_block_bytes / (n_k * 4).max(1)).clamp(1, n_q)
    };
    let mut outs = Vec::with_capacity(heads.div_ceil(heads_per_block));
    for head in (0..heads).step_by(heads_per_block) {
        let g = heads_per_block.min(heads - head);
        let (qg, vg) = (q.narrow(0, head, g)?, v.narrow(0, head, g)?);
        let kt = k.narrow(0, head, g)?.t()?;
        let mut parts = Vec::with_capacity(n_q.div_ceil(queries_per_block));
        for start in (0..n_q).step_by(queries_per_block) {
            let len = queries_per_block.min(n_q - start);
            let scores = qg.narrow(1, start, len)?.matmul(&kt)?;
            let probs = softmax_last_dim(scores, scale)?;
            parts.push(probs.matmul(&vg)?);
        }
        outs.push(if parts.len() == 1 {
            parts.pop().expect("one block")
        } else {
            Tensor::cat(&parts, 1)?
        });
    }
    if outs.len() == 1 {
        Ok(outs.pop().expect("one block"))
    } else {
        Tensor::cat(&outs, 0)
    }
}

/// Multi-head self-attention with a fused qkv projection, optional per-head qk LayerNorm and RoPE.
#[derive(Clone)]
pub(crate) struct Attention {
    qkv: Linear,
    proj: Linear,
    q_norm: Option<LayerNorm>,
    k_norm: Option<LayerNorm>,
    /// The qk norms for the CPU path.
    head_norms: Option<(HeadNorm, HeadNorm)>,
    heads: usize,
}

impl Attention {
    pub fn load(w: &Weights, dim: usize, heads: usize, qk_norm: bool) -> Result<Attention> {
        let head_dim = dim / heads;
        let (q_norm, k_norm) = if qk_norm {
            (
                Some(LayerNorm::load(&w.pp("q_norm"), head_dim, 1e-5)?),
                Some(LayerNorm::load(&w.pp("k_norm"), head_dim, 1e-5)?),
            )
        } else {
            (None, None)
        };
        let head_norms = match (&q_norm, &k_norm) {
            (Some(q), Some(k)) => Some((q.head_norm()?, k.head_norm()?)),
            _ => None,
        };
        Ok(Attention {
            qkv: Linear::load(&w.pp("qkv"), dim, 3 * dim, true)?,
            proj: Linear::load(&w.pp("proj"), dim, dim, true)?,
            q_norm,
            k_norm,
            head_norms,
            heads,
        })
    }

    /// `x`: `[B, N, C]` f32 (already normalised); returns `[B, N, C]` f32.
    pub fn forward(&self, x: &Tensor, rope: Option<&Rope2d>) -> Result<Tensor> {
        let (b, n, c) = x.dims3()?;
        let hd = c / self.heads;
        let qkv = chunked_rows(x, |rows| self.qkv.forward(rows))?;
        if x.device().is_cpu() {
            // One pass per part instead of candle's permutes, norms, rotations and conversions.
            let round = self.qkv.rounds_to_bf16();
            let norms = self.head_norms.as_ref().map(|(q, k)| (q, k));
            let [q, k, v] =
                cpu_products::split_heads(&qkv, self.heads, norms, rope.map(Rope2d::tables), round)?;
            drop(qkv);
            let o = fused_attention(&q, &k, &v, 1.0 / (hd as f32).sqrt())?
                .ok_or_else(|| candle_core::Error::Msg("the CPU attention takes f32".into()))?;
            drop((q, k, v));
            let o = cpu_products::merge_heads(&o, b, round)?;
            return chunked_rows(&o, |rows| self.proj.forward_cpu(rows, false, false));
        }
        // [B, N, 3, H, hd] → [3, B, H, N, hd]
        let qkv = qkv.reshape((b, n, 3, self.heads, hd))?.permute((2, 0, 3, 1, 4))?;
        let prepare = |i: usize, norm: &Option<LayerNorm>| -> Result<Tensor> {
            let mut t = qkv.get(i)?.contiguous()?;
            if let Some(norm) = norm {
                t = norm.forward(&t)?;
            }
            if let Some(rope) = rope {
                t = rope.apply(&t.to_dtype(DType::F32)?)?;
            }
            t.to_dtype(self.qkv.dtype())?.contiguous()
        };
        let q = prepare(0, &self.q_norm)?;
        let k = prepare(1, &self.k_norm)?;
        let v = qkv.get(2)?.contiguous()?;
        drop(qkv);
        let o = attention(&q, &k, &v)?;
        drop((q, k, v));
        let o = o.transpose(1, 2)?.reshape((b, n, c))?;
        chunked_rows(&o, |rows| self.proj.forward(rows)?.to_dtype(DType::F32))
    }
}

/// Applies a token-wise function to `[B, N, C]` in slices of at most [`TOKEN_CHUNK`] tokens.
pub(crate) fn chunked_rows(x: &Tensor, f: impl Fn(&Tensor) -> Result<Tensor>) -> Result<Tensor> {
    let n = x.dim(1)?;
    if n <= TOKEN_CHUNK {
        return f(x);
    }
    let mut parts = Vec::new();
    let mut start = 0;
    while start < n {
        let len = TOKEN_CHUNK.min(n - start);
        parts.push(f(&x.narrow(1, start, len)?)?);
        start += len;
    }
    Tensor::cat(&parts, 1)
}

/// `fc2(gelu_erf(fc1(x)))`.
#[derive(Clone)]
pub(crate) struct Mlp {
    pub fc1: Linear,
    pub fc2: Linear,
}

impl Mlp {
    pub fn load(w: &Weights, dim: usize, hidden: usize, out: usize) -> Result<Mlp> {
        Ok(Mlp {
            fc1: Linear::load(&w.pp("fc1"), dim, hidden, true)?,
            fc2: Linear::load(&w.pp("fc2"), hidden, out, true)?,
        })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        if !x.device().is_cpu() {
            return self.fc2.forward(&gelu_erf(self.fc1.forward(x)?)?);
        }
        // On the CPU the GELU runs on the f32 product; the hidden activations are rounded to bf16
        // once, after it, and go into fc2 as they are.
        let hidden = self.fc1.forward_cpu(x, self.fc1.rounds_to_bf16(), true)?;
        self.fc2.forward_cpu(&hidden, false, false)
    }
}

/// Pre-norm transformer block with LayerScale: `x += γ1·attn(LN1 x)`, `x += γ2·mlp(LN2 x)`.
#[derive(Clone)]
pub(crate) struct Block {
    norm1: LayerNorm,
    attn: Attention,
    ls1: Tensor,
    norm2: LayerNorm,
    mlp: Mlp,
    ls2: Tensor,
}

impl Block {
    pub fn load(
        w: &Weights,
        dim: usize,
        heads: usize,
        mlp_ratio: usize,
        qk_norm: bool,
        eps: f64,
    ) -> Result<Block> {
        Ok(Block {
            norm1: LayerNorm::load(&w.pp("norm1"), dim, eps)?,
            attn: Attention::load(&w.pp("attn"), dim, heads, qk_norm)?,
            ls1: w.small(&[dim], "ls1.gamma")?,
            norm2: LayerNorm::load(&w.pp("norm2"), dim, eps)?,
            mlp: Mlp::load(&w.pp("mlp"), dim, dim * mlp_ratio, dim)?,
            ls2: w.small(&[dim], "ls2.gamma")?,
        })
    }

    /// `x`: `[B, N, C]` f32.
    pub fn forward(&self, x: &Tensor, rope: Option<&Rope2d>) -> Result<Tensor> {
        if x.device().is_cpu() {
            let a = self.attn.forward(&self.norm1.forward(x)?, rope)?;
            let x = cpu_products::add_scaled(&x.to_dtype(DType::F32)?, &a, &self.ls1)?;
            let m = chunked_rows(&x, |rows| self.mlp.forward(&self.norm2.forward(rows)?))?;
            return cpu_products::add_scaled(&x, &m, &self.ls2);
        }
        let a = self.attn.forward(&self.norm1.forward(x)?, rope)?;
        let x = (x + a.broadcast_mul(&self.ls1)?)?;
        let m = chunked_rows(&x, |rows| {
            self.mlp
                .forward(&self.norm2.forward(rows)?)?
                .to_dtype(DType::F32)?
                .broadcast_mul(&self.ls2)
        })?;
        x + m
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::vggt::cpu_kernels::max_abs_diff;

    #[test]
    fn fused_and_blocked_attention_equal_the_plain_softmax() {
        let dev = Device::Cpu;
        let q = Tensor::randn(0f32, 1.0, (2, 3, 50, 8), &dev).unwrap();
        let k = Tensor::randn(0f32, 1.0, (2, 3, 70, 8), &dev).unwrap();
        let v = Tensor::randn(0f32, 1.0, (2, 3, 70, 8), &dev).unwrap();
        let full = attention(&q, &k, &v).unwrap();
        // Reference: explicit softmax over all keys.
        let s = (q.matmul(&k.t().unwrap()).unwrap() / (8f64).sqrt()).unwrap();
        let p = candle_nn::ops::softmax_last_dim(&s).unwrap();
        let reference = p.matmul(&v).unwrap();
        let max_diff = |t: Tensor| max_abs_diff(&t, &reference);
        let diff = max_diff(full);
        assert!(diff < 1e-5, "{diff}");
        // Budgets of 4 whole heads per block (of 6: the last block short), and of 7 query rows of
        // one head (8 blocks per head, the last one short).
        let heads = |t: &Tensor| t.reshape((6, t.dim(2).unwrap(), 8)).unwrap();
        let (q, k, v) = (heads(&q), heads(&k), heads(&v));
        let scale = 1.0 / (8f32).sqrt();
        for budget in [4 * 50 * 70 * 4, 7 * 70 * 4] {
            let blocked = attention_in_blocks(&q, &k, &v, scale, budget).unwrap();
            let diff = max_diff(blocked.reshape((2, 3, 50, 8)).unwrap());
            assert!(diff < 1e-5, "budget {budget}: {diff}");
        }
    }

    #[test]
    fn fused_attention_across_block_edges() {
        // 130 queries (two blocks of 64 and a short one), 1100 keys (two blocks of 512 and a short
        // one), head size 64; scores up to about ±30 so the running maximum changes between blocks.
        let dev = Device::Cpu;
        let q = (Tensor::randn(0f32, 1.0, (3, 130, 64), &dev).unwrap() * 4.0).unwrap();
        let k = Tensor::randn(0f32, 1.0, (3, 1100, 64), &dev).unwrap();
        let v = Tensor::randn(0f32, 1.0, (3, 1100, 64), &dev).unwrap();
        let scale = 0.125f32;
        let fused = fused_attention(&q, &k, &v, scale)
            .unwrap()
            .expect("the CPU takes the fused path");
        let s = (q.matmul(&k.t().unwrap()).unwrap() * f64::from(scale)).unwrap();
        let reference = candle_nn::ops::softmax_last_dim(&s).unwrap().matmul(&v).unwrap();
        let diff = max_abs_diff(&fused, &reference);
        assert!(diff < 2e-5, "{diff}");
    }

    /// `cargo test --release --lib -- --ignored --nocapture attention_speed`: VGGT-1B's global
    /// attention over 4 frames at 518×392 (16 heads × 4164 tokens × 64), fused against blocked.
    #[test]
    #[ignore]
    fn attention_speed() {
        let dev = Device::Cpu;
        let (heads, n, d) = (16, 4164, 64);
        let t = || Tensor::randn(0f32, 1.0, (heads, n, d), &dev).unwrap();
        let (q, k, v) = (t(), t(), t());
        let gflop = 4.0 * (heads * n * n * d) as f64 / 1e9;
        for round in 0..2 {
            let t0 = std::time::Instant::now();
            let fused = fused_attention(&q, &k, &v, 0.125).unwrap().unwrap();
            let fused_s = t0.elapsed().as_secs_f64();
            let t0 = std::time::Instant::now();
            let blocked = attention_in_blocks(&q, &k, &v, 0.125, SCORE_BLOCK_BYTES).unwrap();
            let blocked_s = t0.elapsed().as_secs_f64();
            let diff = (fused - blocked).unwrap().abs().unwrap().max_all().unwrap();
            crate::outln!(
                "round {round}: fused {fused_s:.2} s ({:.1} GFLOP/s), blocked {blocked_s:.2} s ({:.1} GFLOP/s), \
                 max difference {diff}",
                gflop / fused_s,
                gflop / blocked_s
            );
        }
    }
}
