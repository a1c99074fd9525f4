//! From poses to a vehicle's state: the position along its road from the latest pose, the
//! speed from odometry when the robot has it, else from the position's filtered differences;
//! and, at the end, how noisy the localization really was.

/// The speed from position differences, low-pass filtered (time constant `tau`, s): mocap
/// poses at 100 Hz with millimetre noise make raw differences useless.
#[derive(Debug, Clone)]
pub struct SpeedFromPoses {
    tau: f64,
    last: Option<(f64, f64)>,
    v: Option<f64>,
}

impl SpeedFromPoses {
    pub fn new(tau: f64) -> SpeedFromPoses {
        SpeedFromPoses {
            tau,
            last: None,
            v: None,
        }
    }

    /// A new position `x` (m along the road) captured at `t` (s); the speed estimate. A pose
    /// not newer than the last one is ignored.
    pub fn update(&mut self, t: f64, x: f64) -> Option<f64> {
        match self.last {
            Some((t0, _)) if t <= t0 => return self.v,
            Some((t0, x0)) => {
                let dt = t - t0;
                let raw = (x - x0) / dt;
                let gain = 1.0 - (-dt / self.tau).exp();
                self.v = Some(match self.v {
                    Some(v) => v + gain * (raw - v),
                    None => raw,
                });
            }
            None => {}
        }
        self.last = Some((t, x));
        self.v
    }

    pub fn speed(&self) -> Option<f64> {
        self.v
    }
}

/// What the localization's noise was, measured as the residuals of the positions against a
/// local quadratic fit (over `half` samples either side): for a robot that moves smoothly,
/// what is left is the noise.
#[derive(Debug, Clone, PartialEq)]
pub struct Residuals {
    pub samples: usize,
    /// Root mean square, m.
    pub rms: f64,
    /// 99th percentile of the absolute residual, m.
    pub p99: f64,
    pub max: f64,
}

/// The residuals of `(t, x)` samples (in time order) against local quadratic fits; `None`
/// with fewer than `2 half + 1` samples.
pub fn residuals(samples: &[(f64, f64)], half: usize) -> Option<Residuals> {
    let n = samples.len();
    if half == 0 || n < 2 * half + 1 {
        return None;
    }
    let mut r = Vec::with_capacity(n - 2 * half);
    for i in half..n - half {
        let window = &samples[i - half..=i + half];
        let (tc, xc) = samples[i];
        // Least squares of x - xc on (1, dt, dt^2), dt from the centre: normal equations.
        let mut m = [[0.0f64; 3]; 3];
        let mut b = [0.0f64; 3];
        for &(t, x) in window {
            let d = t - tc;
            let row = [1.0, d, d * d];
            for a in 0..3 {
                for c in 0..3 {
                    m[a][c] += row[a] * row[c];
                }
                b[a] += row[a] * (x - xc);
            }
        }
        let Some(coef) = solve3(m, b) else {
            continue;
        };
        // The fit's value at the centre is coef[0]; the residual is the sample minus it.
        r.push(-coef[0]);
    }
    if r.is_empty() {
        return None;
    }
    let rms = (r.iter().map(|e| e * e).sum::<f64>() / r.len() as f64).sqrt();
    let mut abs: Vec<f64> = r.iter().map(|e| e.abs()).collect();
    abs.sort_by(f64::total_cmp);
    let p99 = abs[((abs.len() as f64 * 0.99).ceil() as usize).clamp(1, abs.len()) - 1];
    Some(Residuals {
        samples: r.len(),
        rms,
        p99,
        max: *abs.last().expect("non-empty"),
    })
}

/// Solves a 3x3 system by Cramer's rule; `None` if it is singular.
fn solve3(m: [[f64; 3]; 3], b: [f64; 3]) -> Option<[f64; 3]> {
    let det = |a: [[f64; 3]; 3]| {
        a[0][0] * (a[1][1] * a[2][2] - a[1][2] * a[2][1])
            - a[0][1] * (a[1][0] * a[2][2] - a[1][2] * a[2][0])
            + a[0][2] * (a[1][0] * a[2][1] - a[1][1] * a[2][0])
    };
    let d = det(m);
    if d.abs() < 1e-18 {
        return None;
    }
    let mut out = [0.0; 3];
    for (k, o) in out.iter_mut().enumerate() {
        let mut mk = m;
        for row in 0..3 {
            mk[row][k] = b[row];
        }
        *o = det(mk) / d;
    }
    Some(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_speed_from_poses_converges_on_a_steady_robot() {
        let mut s = SpeedFromPoses::new(0.1);
        for k in 0..200 {
            let t = f64::from(k) * 0.01;
            s.update(t, 0.6 * t);
        }
        assert!((s.speed().unwrap() - 0.6).abs() < 1e-9);
        // A repeated or older stamp changes nothing.
        let v = s.speed();
        assert_eq!(s.update(1.0, 99.0), v);
    }

    #[test]
    fn residuals_measure_the_noise_not_the_motion() {
        // A robot accelerating smoothly, with +-2 mm of alternating noise.
        let samples: Vec<(f64, f64)> = (0..500)
            .map(|k| {
                let t = f64::from(k) * 0.01;
                let noise = if k % 2 == 0 { 0.002 } else { -0.002 };
                (t, 0.3 * t + 0.2 * t * t + noise)
            })
            .collect();
        let r = residuals(&samples, 5).unwrap();
        // A symmetric window of 11 samples leaves about 2 mm (a bit less: the fit takes some).
        assert!(r.rms > 0.0015 && r.rms < 0.0025, "{r:?}");
        let clean: Vec<(f64, f64)> = samples
            .iter()
            .map(|&(t, _)| (t, 0.3 * t + 0.2 * t * t))
            .collect();
        assert!(residuals(&clean, 5).unwrap().max < 1e-9);
        assert_eq!(residuals(&samples[..5], 5), None);
    }
}
