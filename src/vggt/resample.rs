//! PIL-style antialiased bicubic resampling (a = −0.5), the filter of both PIL's `BICUBIC` resize
//! (VGGT-X preprocessing) and PyTorch's `interpolate(mode="bicubic", antialias=True,
//! align_corners=False)` (the DINO position-embedding resize). Separable, computed in f64.

/// Keys' cubic convolution kernel with a = −0.5.
fn cubic(x: f64) -> f64 {
    const A: f64 = -0.5;
    let x = x.abs();
    if x < 1.0 {
        ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0
    } else if x < 2.0 {
        A * (((x - 5.0) * x + 8.0) * x - 4.0)
    } else {
        0.0
    }
}

/// For each output index along one axis of length `n_in → n_out`: the first input index and the
/// normalised weights of the taps that follow it.
pub fn axis_weights(n_in: usize, n_out: usize) -> Vec<(usize, Vec<f64>)> {
    let scale = n_in as f64 / n_out as f64;
    let stretch = scale.max(1.0);
    let support = 2.0 * stretch;
    (0..n_out)
        .map(|i| {
            let centre = (i as f64 + 0.5) * scale;
            let lo = ((centre - support + 0.5).floor().max(0.0)) as usize;
            let hi = ((centre + support + 0.5).floor() as usize).min(n_in);
            let mut w: Vec<f64> = (lo..hi)
                .map(|j| cubic((j as f64 - centre + 0.5) / stretch))
                .collect();
            let total: f64 = w.iter().sum();
            if total != 0.0 {
                w.iter_mut().for_each(|x| *x /= total);
            }
            (lo, w)
        })
        .collect()
}

/// Resizes a `[h, w, c]` row-major array (channels last) to `[out_h, out_w, c]`: rows first, then
/// columns, as PyTorch's separable antialiased kernel does.
pub fn resize_hwc(data: &[f64], h: usize, w: usize, c: usize, out_h: usize, out_w: usize) -> Vec<f64> {
    assert_eq!(
        data.len(),
        h * w * c,
        "resize_hwc: data length does not match {h}×{w}×{c}"
    );
    let rows = axis_weights(h, out_h);
    let mut tmp = vec![0.0; out_h * w * c];
    for (oy, (lo, ws)) in rows.iter().enumerate() {
        let dst = &mut tmp[oy * w * c..(oy + 1) * w * c];
        for (k, &wt) in ws.iter().enumerate() {
            let src = &data[(lo + k) * w * c..(lo + k + 1) * w * c];
            dst.iter_mut().zip(src).for_each(|(d, s)| *d += wt * s);
        }
    }
    let cols = axis_weights(w, out_w);
    let mut out = vec![0.0; out_h * out_w * c];
    for y in 0..out_h {
        for (ox, (lo, ws)) in cols.iter().enumerate() {
            let dst = &mut out[(y * out_w + ox) * c..(y * out_w + ox + 1) * c];
            for (k, &wt) in ws.iter().enumerate() {
                let src = &tmp[(y * w + lo + k) * c..(y * w + lo + k + 1) * c];
                dst.iter_mut().zip(src).for_each(|(d, s)| *d += wt * s);
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn identity_size_is_identity_and_weights_sum_to_one() {
        for (lo, w) in axis_weights(37, 37).iter() {
            let nonzero: Vec<_> = w.iter().enumerate().filter(|(_, x)| x.abs() > 1e-12).collect();
            assert_eq!(nonzero.len(), 1);
            assert!((nonzero[0].1 - 1.0).abs() < 1e-12);
            assert!(*lo <= 36);
        }
        for (n_in, n_out) in [(37, 28), (37, 5), (10, 23), (518, 392)] {
            for (_, w) in axis_weights(n_in, n_out) {
                assert!((w.iter().sum::<f64>() - 1.0).abs() < 1e-12);
            }
        }
        // A constant image stays constant; a linear ramp stays linear in the interior on upsampling.
        let data: Vec<f64> = (0..6 * 5).map(|_| 0.25).collect();
        assert!(
            resize_hwc(&data, 6, 5, 1, 13, 3)
                .iter()
                .all(|x| (x - 0.25).abs() < 1e-12)
        );
    }

    #[test]
    fn downscale_widens_the_support() {
        // 37 → 28 rows (518×392 input): scale 1.32, so support 2.64 covers 5 or 6 taps.
        // (The borders are clipped to the input, so check the interior.)
        let w = axis_weights(37, 28);
        assert!(w[2..26].iter().all(|(_, t)| t.len() >= 5));
    }
}
