//! What the flex convolution applies to each block of output while it is in cache: a scale and
//! shift per channel, a residual and an activation, in loops that vectorise.

use super::Activation;

/// What the flex correlation does to each output value `v` of channel `c` while its block is in
/// cache: `activation(v * scale[c] + shift[c] + residual)`, each part where given.
#[derive(Clone, Copy)]
pub(super) struct Epilogue<'a> {
    /// Per channel, multiplying.
    pub scale: Option<&'a [f32]>,
    /// Per channel, added.
    pub shift: Option<&'a [f32]>,
    /// Laid out as the output.
    pub residual: Option<&'a [f32]>,
    /// Applied last.
    pub activation: Activation,
}

impl Epilogue<'_> {
    /// The plain correlation.
    pub(crate) const NONE: Self = Epilogue {
        scale: None,
        shift: None,
        residual: None,
        activation: Activation::Identity,
    };

    /// Applied to `values` of `channel`, which start at element `offset` of the output.
    #[inline(always)]
    pub(crate) fn apply(&self, values: &mut [f32], channel: usize, offset: usize) {
        let (s, b) = (
            self.scale.map_or(1.0, |s| s[channel]),
            self.shift.map_or(0.0, |s| s[channel]),
        );
        let residual = self.residual.map(|r| &r[offset..][..values.len()]);
        if (s, b, residual, self.activation) == (1.0, 0.0, None, Activation::Identity) {
            return;
        }
        // One loop per activation, so that each is vectorised.
        match self.activation {
            Activation::Identity => scale_shift(values, s, b, residual, |v| v),
            Activation::Relu => scale_shift(values, s, b, residual, |v| v.max(0.0)),
            Activation::Elu => scale_shift(values, s, b, residual, elu),
        }
    }
}

/// `values[i] = f(values[i] * s + b + residual[i])`.
#[inline(always)]
fn scale_shift(
    values: &mut [f32],
    s: f32,
    b: f32,
    residual: Option<&[f32]>,
    f: impl Fn(f32) -> f32,
) {
    match residual {
        Some(r) => values
            .iter_mut()
            .zip(r)
            .for_each(|(v, r)| *v = f(*v * s + b + r)),
        None => values.iter_mut().for_each(|v| *v = f(*v * s + b)),
    }
}

/// ELU (alpha 1) without a call to libm, so that its loop is vectorised: `exp(x) - 1` below
/// zero as `2^n (expm1(r)) + (2^n - 1)` with `x = n ln 2 + r`, `|r| <= ln 2 / 2`, `expm1(r)` by
/// its Taylor series to degree 7 (error under 1e-8). Within 2 ulp of `f32::exp_m1`.
#[inline(always)]
fn elu(x: f32) -> f32 {
    // Rounds to the nearest integer while that is exact (|x| < 2^22); `round` is a call on
    // the baseline target.
    const ROUND: f32 = 12_582_912.0;
    const LN2_HI: f32 = 0.693_145_75;
    const LN2_LO: f32 = 1.428_606_8e-6;
    let t = x.clamp(-87.0, 0.0);
    let n = (t * std::f32::consts::LOG2_E + ROUND) - ROUND;
    let r = (t - n * LN2_HI) - n * LN2_LO;
    let p = r + r
        * r
        * (0.5
            + r * (1.0 / 6.0
                + r * (1.0 / 24.0 + r * (1.0 / 120.0 + r * (1.0 / 720.0 + r / 5040.0)))));
    let scale = f32::from_bits(((n as i32 + 127) as u32) << 23);
    let below = scale * p + (scale - 1.0);
    if x > 0.0 {
        x
    } else {
        below
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn elu_is_within_two_ulp_of_libm() {
        for i in 0..=200_000 {
            let x = -20.0 + i as f32 * 1e-4;
            let want = if x > 0.0 { x } else { x.exp_m1() };
            let got = super::elu(x);
            let ulp = f32::EPSILON * want.abs().max(f32::MIN_POSITIVE);
            assert!(
                (got - want).abs() <= 2.0 * ulp,
                "elu({x}) = {got}, libm {want}"
            );
        }
        assert_eq!(super::elu(-200.0), -1.0);
    }
}
