//! SplitMix64: a tiny, fixed PRNG, so that a seed gives the same split and the same synthetic dataset on every
//! machine and every version (a library PRNG may change its stream between releases).

pub(crate) struct SplitMix64(pub(crate) u64);

impl SplitMix64 {
    /// A stream for `name` under `seed`: the seed mixed with the name (FNV-1a), so adding a name never reshuffles
    /// another's stream.
    pub(crate) fn stream(seed: u64, name: &str) -> Self {
        let mut h = seed ^ 0x243f_6a88_85a3_08d3;
        for b in name.bytes() {
            h = (h ^ b as u64).wrapping_mul(0x0000_0100_0000_01b3);
        }
        Self(h)
    }

    pub(crate) fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }

    /// Uniform in [0, 1).
    pub(crate) fn unit(&mut self) -> f32 {
        (self.next() >> 40) as f32 / (1u64 << 24) as f32
    }

    pub(crate) fn range(&mut self, lo: f32, hi: f32) -> f32 {
        lo + (hi - lo) * self.unit()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_stream_is_fixed() {
        assert_eq!(SplitMix64(0).next(), 0xe220_a839_7b1d_cdaf);
    }
}
