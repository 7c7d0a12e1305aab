//! Globally adaptive Gauss–Kronrod quadrature (the 7-point Gauss rule embedded in the
//! 15-point Kronrod rule, QUADPACK's QK15 and QAG strategy): the interval with the
//! largest error estimate is bisected until the total estimate is below a relative
//! tolerance of the integral, or the budget of evaluations is spent. For the positive,
//! smooth integrands of the ray rule. [`integrate_par`] evaluates the 15 points of
//! each rule in parallel (for an integrand that is itself an integral): the points
//! are summed in the same order, so it returns the same bits as [`integrate`].

/// Kronrod abscissae on [0, 1] (symmetric about 0; odd indices are the Gauss nodes).
const XGK: [f64; 8] = [
    0.991_455_371_120_812_6,
    0.949_107_912_342_758_5,
    0.864_864_423_359_769_1,
    0.741_531_185_599_394_4,
    0.586_087_235_467_691_1,
    0.405_845_151_377_397_2,
    0.207_784_955_007_898_5,
    0.0,
];
/// Kronrod weights.
const WGK: [f64; 8] = [
    0.022_935_322_010_529_22,
    0.063_092_092_629_978_55,
    0.104_790_010_322_250_2,
    0.140_653_259_715_525_9,
    0.169_004_726_639_267_9,
    0.190_350_578_064_785_4,
    0.204_432_940_075_298_9,
    0.209_482_141_084_727_8,
];
/// Gauss weights of XGK[1], XGK[3], XGK[5], XGK[7].
const WG: [f64; 4] = [
    0.129_484_966_168_869_7,
    0.279_705_391_489_276_7,
    0.381_830_050_505_118_9,
    0.417_959_183_673_469_4,
];

/// The 15 abscissae of the rule on [a, b]: the centre, then c - dx_j, c + dx_j.
fn abscissae(a: f64, b: f64) -> [f64; 15] {
    let c = 0.5 * (a + b);
    let h = 0.5 * (b - a);
    let mut x = [c; 15];
    for j in 0..7 {
        let dx = h * XGK[j];
        x[1 + 2 * j] = c - dx;
        x[2 + 2 * j] = c + dx;
    }
    x
}

/// The rule from the integrand at [`abscissae`]: (Kronrod estimate,
/// |Kronrod - Gauss|).
fn combine(fx: &[f64; 15], a: f64, b: f64) -> (f64, f64) {
    let h = 0.5 * (b - a);
    let fc = fx[0];
    let mut k = WGK[7] * fc;
    let mut g = WG[3] * fc;
    for j in 0..7 {
        let s = fx[1 + 2 * j] + fx[2 + 2 * j];
        k += WGK[j] * s;
        if j % 2 == 1 {
            g += WG[j / 2] * s;
        }
    }
    (k * h, ((k - g) * h).abs())
}

/// One 15-point rule on [a, b]: (Kronrod estimate, |Kronrod - Gauss|).
fn rule(f: &mut impl FnMut(f64) -> f64, a: f64, b: f64) -> (f64, f64) {
    let x = abscissae(a, b);
    let mut fx = [0.0; 15];
    for (v, &xi) in fx.iter_mut().zip(&x) {
        *v = f(xi);
    }
    combine(&fx, a, b)
}

/// The same with the 15 points evaluated in parallel.
fn rule_par(f: &(impl Fn(f64) -> f64 + Sync), a: f64, b: f64) -> (f64, f64) {
    use rayon::prelude::*;
    let x = abscissae(a, b);
    let mut fx = [0.0; 15];
    fx.par_iter_mut()
        .zip(x.par_iter())
        .for_each(|(v, &xi)| *v = f(xi));
    combine(&fx, a, b)
}

/// The integral of `f` over [breaks[0], breaks[last]], starting from the intervals
/// between consecutive `breaks` (put them where the integrand changes its scale: a
/// rule whose nodes all miss a narrow peak cannot see it), to relative tolerance
/// `tol`, with at most `max_rules` 15-point rules; None when the budget ran out first.
pub(crate) fn integrate(
    mut f: impl FnMut(f64) -> f64,
    breaks: &[f64],
    tol: f64,
    max_rules: usize,
) -> Option<f64> {
    adapt(|a, b| rule(&mut f, a, b), breaks, tol, max_rules, || false)
}

/// [`integrate`] with the points of each rule evaluated in parallel, stopping (None)
/// as soon as `exhausted` says so after a rule (a budget the integrand counts).
pub(crate) fn integrate_par(
    f: impl Fn(f64) -> f64 + Sync,
    breaks: &[f64],
    tol: f64,
    max_rules: usize,
    exhausted: impl Fn() -> bool,
) -> Option<f64> {
    adapt(|a, b| rule_par(&f, a, b), breaks, tol, max_rules, exhausted)
}

/// The adaptive strategy over a rule on [a, b].
fn adapt(
    mut rule: impl FnMut(f64, f64) -> (f64, f64),
    breaks: &[f64],
    tol: f64,
    max_rules: usize,
    exhausted: impl Fn() -> bool,
) -> Option<f64> {
    let mut parts = Vec::with_capacity(breaks.len());
    for w in breaks.windows(2) {
        parts.push((w[0], w[1], rule(w[0], w[1])));
        if exhausted() {
            return None;
        }
    }
    let mut rules = parts.len();
    loop {
        let (total, err): (f64, f64) = parts
            .iter()
            .fold((0.0, 0.0), |(t, e), p| (t + p.2 .0, e + p.2 .1));
        if !total.is_finite() {
            return None;
        }
        if err <= tol * total.abs() {
            return Some(total);
        }
        if rules + 2 > max_rules {
            return None;
        }
        let worst = parts
            .iter()
            .enumerate()
            .max_by(|x, y| x.1 .2 .1.total_cmp(&y.1 .2 .1))
            .map(|(i, _)| i)?;
        let (lo, hi, _) = parts.swap_remove(worst);
        let mid = 0.5 * (lo + hi);
        if !(mid > lo && mid < hi) {
            // No room left to bisect: the estimate is as good as double precision.
            return Some(total);
        }
        parts.push((lo, mid, rule(lo, mid)));
        parts.push((mid, hi, rule(mid, hi)));
        rules += 2;
        if exhausted() {
            return None;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The 15-point Kronrod rule is exact to degree 22, its Gauss part to degree 13:
    /// the constants are right.
    #[test]
    fn the_rules_are_exact_to_their_degree() {
        for deg in 0..=22 {
            let (k, e) = rule(&mut |x: f64| x.powi(deg), -1.0, 1.0);
            let want = if deg % 2 == 0 {
                2.0 / (deg as f64 + 1.0)
            } else {
                0.0
            };
            assert!((k - want).abs() < 1e-15, "degree {deg}: {k} vs {want}");
            if deg <= 13 {
                assert!(e < 1e-15, "degree {deg}: Gauss differs by {e}");
            }
        }
        let (_, e) = rule(&mut |x: f64| x.powi(14), -1.0, 1.0);
        assert!(e > 1e-6, "the Gauss rule cannot be exact at degree 14");
    }

    /// A sharp peak at an end and a kink are resolved to the tolerance; a budget too
    /// small is reported, not a wrong number.
    #[test]
    fn adaptive_bisection_meets_the_tolerance_or_says_so() {
        let want = (1.0 - (-2e4f64).exp()) / 1e4;
        let got = integrate(|u| (-1e4 * (1.0 - u)).exp(), &[-1.0, 1.0], 1e-12, 400).unwrap();
        assert!(((got - want) / want).abs() < 1e-11, "{got} vs {want}");
        let got = integrate(|x: f64| x.abs().sqrt(), &[-1.0, 2.0], 1e-10, 2000).unwrap();
        let want = 2.0 / 3.0 * (1.0 + 2f64.powf(1.5));
        assert!(((got - want) / want).abs() < 1e-9, "{got} vs {want}");
        assert!(integrate(|x: f64| x.abs().sqrt(), &[-1.0, 2.0], 1e-14, 5).is_none());
        // A peak far narrower than the first rule's node spacing: found only when a
        // break is put at its scale.
        let narrow = |x: f64| (-0.5 * (x / 1e-6).powi(2)).exp();
        let want = 1e-6 * (std::f64::consts::PI / 2.0).sqrt();
        let got = integrate(narrow, &[0.0, 1e-6, 1e-5, 1.0], 1e-12, 400).unwrap();
        assert!(((got - want) / want).abs() < 1e-11, "{got} vs {want}");
    }

    /// The parallel rule returns the serial one's bits, and stops when its budget says.
    #[test]
    fn the_parallel_rule_is_the_serial_one() {
        let f = |x: f64| (-1e3 * (1.0 - x)).exp() + x.abs().sqrt();
        let breaks = [-1.0, 0.0, 0.9, 1.0];
        let serial = integrate(f, &breaks, 1e-12, 400).unwrap();
        let parallel = integrate_par(f, &breaks, 1e-12, 400, || false).unwrap();
        assert_eq!(serial.to_bits(), parallel.to_bits());
        let calls = std::sync::atomic::AtomicUsize::new(0);
        let counted = |x: f64| {
            calls.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            f(x)
        };
        let exhausted = || calls.load(std::sync::atomic::Ordering::Relaxed) >= 45;
        assert!(integrate_par(counted, &breaks, 1e-12, 400, exhausted).is_none());
        assert_eq!(calls.into_inner(), 45);
    }
}
