//! Box spaces: per-dimension `[low, high]` bounds, as Gymnasium's `spaces.Box`.

use rand::Rng;

/// A box of `f64` vectors with per-dimension bounds (infinite bounds allowed).
#[derive(Debug, Clone, PartialEq)]
pub struct BoxSpace {
    low: Vec<f64>,
    high: Vec<f64>,
}

impl BoxSpace {
    /// A box from its bounds. Panics unless both have the same length and
    /// `low[i] <= high[i]` (a programming error, not user input).
    pub fn new(low: Vec<f64>, high: Vec<f64>) -> Self {
        assert_eq!(low.len(), high.len(), "invariant: bounds of equal length");
        assert!(
            low.iter().zip(&high).all(|(l, h)| l <= h),
            "invariant: low <= high in every dimension"
        );
        Self { low, high }
    }

    /// The unbounded box of dimension `dim`.
    pub fn unbounded(dim: usize) -> Self {
        Self::new(vec![f64::NEG_INFINITY; dim], vec![f64::INFINITY; dim])
    }

    /// Dimension.
    pub fn dim(&self) -> usize {
        self.low.len()
    }

    /// Lower bounds.
    pub fn low(&self) -> &[f64] {
        &self.low
    }

    /// Upper bounds.
    pub fn high(&self) -> &[f64] {
        &self.high
    }

    /// Whether every bound is finite.
    pub fn is_bounded(&self) -> bool {
        self.low.iter().chain(&self.high).all(|v| v.is_finite())
    }

    /// Whether `x` has the right width and lies inside the bounds (NaN never does).
    pub fn contains(&self, x: &[f64]) -> bool {
        x.len() == self.dim()
            && x.iter()
                .zip(self.low.iter().zip(&self.high))
                .all(|(v, (l, h))| *l <= *v && *v <= *h)
    }

    /// Clips `x` into the box in place (Gymnasium's `ClipAction`).
    pub fn clip_in_place(&self, x: &mut [f64]) {
        debug_assert_eq!(x.len(), self.dim());
        for (v, (l, h)) in x.iter_mut().zip(self.low.iter().zip(&self.high)) {
            *v = v.clamp(*l, *h);
        }
    }

    /// A uniform sample of a bounded box. Panics on an unbounded one.
    pub fn sample<R: Rng + ?Sized>(&self, rng: &mut R) -> Vec<f64> {
        assert!(self.is_bounded(), "invariant: sampling needs a bounded box");
        self.low
            .iter()
            .zip(&self.high)
            .map(|(l, h)| if l < h { rng.random_range(*l..*h) } else { *l })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn contains_and_clip() {
        let space = BoxSpace::new(vec![-1.0, -0.4], vec![1.0, 0.4]);
        assert!(space.contains(&[0.5, -0.4]));
        assert!(!space.contains(&[0.5, 0.41]));
        assert!(!space.contains(&[f64::NAN, 0.0]));
        assert!(!space.contains(&[0.0]));
        let mut x = [3.0, -2.0];
        space.clip_in_place(&mut x);
        assert_eq!(x, [1.0, -0.4]);
    }

    #[test]
    fn samples_lie_inside() {
        let space = BoxSpace::new(vec![-1.0, 0.0, 2.0], vec![1.0, 0.5, 2.0]);
        let mut rng = rand_pcg::Pcg64::seed_from_u64(3);
        for _ in 0..1000 {
            assert!(space.contains(&space.sample(&mut rng)));
        }
        assert!(!BoxSpace::unbounded(2).is_bounded());
    }
}
