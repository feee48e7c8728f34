//! The statistics of `p` that the fitters and the post-run analysis share: the entropy of a
//! histogram, and the two-sample Kolmogorov–Smirnov statistic with its exact p-value.
//!
//! Entropy: the values are counted in `bins` equal bins of [0, 1] (the last one closed, like
//! numpy's `histogram`), and `−Σ q·log(q)` is taken over the non-empty bins, in base `base`
//! (`scipy.stats.entropy` of the counts). KS: the largest gap between the two empirical CDFs;
//! its p-value is `P(D ≥ d)` under the null, computed exactly by counting lattice paths (the
//! method `scipy.stats.ks_2samp` uses by default for samples of up to 10,000 values).

/// Entropy of values in [0, 1] over `bins` equal bins (numpy's edges: the last bin is closed).
pub fn entropy(values: &[f64], bins: usize, base: f64) -> f64 {
    if values.is_empty() || bins == 0 {
        return 0.0;
    }
    let mut counts = vec![0usize; bins];
    for &v in values {
        let v = v.clamp(0.0, 1.0);
        // numpy places a value on an edge in the bin to its right, except the last edge.
        let edges = |k: usize| k as f64 / bins as f64;
        let mut i = ((v * bins as f64) as usize).min(bins - 1);
        while i > 0 && v < edges(i) {
            i -= 1;
        }
        while i + 1 < bins && v >= edges(i + 1) {
            i += 1;
        }
        counts[i] += 1;
    }
    let n = values.len() as f64;
    let h: f64 = counts
        .iter()
        .filter(|&&c| c > 0)
        .map(|&c| {
            let q = c as f64 / n;
            -q * q.ln()
        })
        .sum();
    h / base.ln()
}

/// Two-sample KS statistic: the largest gap between the two empirical CDFs.
pub fn ks_statistic(a: &[f64], b: &[f64]) -> f64 {
    let mut a = a.to_vec();
    let mut b = b.to_vec();
    a.sort_by(f64::total_cmp);
    b.sort_by(f64::total_cmp);
    let (mut i, mut j, mut d) = (0usize, 0usize, 0f64);
    while i < a.len() && j < b.len() {
        let x = a[i].min(b[j]);
        while i < a.len() && a[i] <= x {
            i += 1;
        }
        while j < b.len() && b[j] <= x {
            j += 1;
        }
        d = d.max((i as f64 / a.len() as f64 - j as f64 / b.len() as f64).abs());
    }
    d
}

fn gcd(a: usize, b: usize) -> usize {
    if b == 0 { a } else { gcd(b, a % b) }
}

/// `P(D ≥ d)` for samples of sizes `m` and `n` under the null hypothesis: one minus the
/// fraction of the monotone lattice paths from (0, 0) to (m, n) that stay strictly inside
/// `|i/m − j/n| < d`. The fraction is carried as a probability (each step weighs the two ways
/// in), so no binomial coefficient ever overflows.
pub fn ks_pvalue(m: usize, n: usize, d: f64) -> f64 {
    if m == 0 || n == 0 {
        return 1.0;
    }
    let g = gcd(m, n);
    let lcm = (m / g) * n;
    // d is a multiple of 1/lcm; work with the integer h = d·lcm, as |i·n − j·m| < h·g.
    let h = (d * lcm as f64).round() as i64;
    if h <= 0 {
        return 1.0;
    }
    let limit = h * g as i64;
    let inside = |i: usize, j: usize| ((i * n) as i64 - (j * m) as i64).abs() < limit;
    // f[j]: fraction of paths to (i, j) that stayed inside, for the current column i.
    let mut f = vec![0.0f64; n + 1];
    f[0] = 1.0;
    for j in 1..=n {
        f[j] = if inside(0, j) { f[j - 1] } else { 0.0 };
    }
    for i in 1..=m {
        f[0] = if inside(i, 0) { f[0] } else { 0.0 };
        for j in 1..=n {
            f[j] = if inside(i, j) {
                let w = (i + j) as f64;
                (i as f64 / w) * f[j] + (j as f64 / w) * f[j - 1]
            } else {
                0.0
            };
        }
    }
    (1.0 - f[n]).clamp(0.0, 1.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ks_pvalue_small_cases_by_hand() {
        // One value each: D is 1 whenever they differ, and every path touches the corner.
        assert_eq!(ks_pvalue(1, 1, 1.0), 1.0);
        // m = n = 2, D = 1: the paths that go all the way one way first: 2 of 6.
        assert!((ks_pvalue(2, 2, 1.0) - 2.0 / 6.0).abs() < 1e-15);
        assert_eq!(ks_pvalue(3, 4, 0.0), 1.0);
    }

    #[test]
    fn entropy_follows_numpy_edges() {
        // 0.1 sits on an edge: numpy puts it in the second bin.
        assert!((entropy(&[0.05, 0.1], 10, 2.0) - 1.0).abs() < 1e-12);
        assert_eq!(entropy(&[1.0, 0.95], 10, 2.0), 0.0);
    }
}
