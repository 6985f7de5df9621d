//! A deterministic fault injector for UDP streams, for the fault tests and the soak tool:
//! it turns a clean sequence of datagrams into what a hostile network delivers — loss,
//! bursts, reordering, duplication — and mixes in garbage, empty and oversized datagrams.
//!
//! Owns: [`FaultPlan`] and [`mangle`]. Seeded (xorshift), so a run is reproducible.

/// What to do to a stream, as probabilities per datagram.
#[derive(Debug, Clone, Copy)]
pub struct FaultPlan {
    pub seed: u64,
    pub loss: f64,
    pub duplicate: f64,
    /// Swap a datagram with the next one.
    pub reorder: f64,
    /// Drop this many datagrams in a row, once, starting at `burst_at`.
    pub burst: usize,
    pub burst_at: usize,
    /// Insert a garbage datagram after a datagram with this probability.
    pub garbage: f64,
    /// Insert a 0-byte datagram with this probability.
    pub empty: f64,
    /// Insert a datagram of this many garbage bytes with probability `big_p` (0 = never).
    pub big: usize,
    pub big_p: f64,
    /// Datagrams before this index are never touched (the skeleton message, say).
    pub protect_first: usize,
}

impl Default for FaultPlan {
    fn default() -> Self {
        FaultPlan {
            seed: 0x5eed,
            loss: 0.10,
            duplicate: 0.05,
            reorder: 0.05,
            burst: 20,
            burst_at: 400,
            garbage: 0.10,
            empty: 0.02,
            big: 65000,
            big_p: 0.005,
            protect_first: 1,
        }
    }
}

struct Rng(u64);

impl Rng {
    fn next(&mut self) -> f64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        (self.0 >> 11) as f64 / (1u64 << 53) as f64
    }
}

/// The datagrams a hostile network would deliver for `clean`.
pub fn mangle(clean: &[Vec<u8>], plan: &FaultPlan) -> Vec<Vec<u8>> {
    let mut rng = Rng(plan.seed.max(1));
    let mut out: Vec<Vec<u8>> = Vec::with_capacity(clean.len() * 2);
    let mut i = 0;
    while i < clean.len() {
        let d = &clean[i];
        if i < plan.protect_first {
            out.push(d.clone());
            i += 1;
            continue;
        }
        if i >= plan.burst_at && i < plan.burst_at + plan.burst {
            i += 1;
            continue;
        }
        if rng.next() < plan.reorder && i + 1 < clean.len() {
            out.push(clean[i + 1].clone());
            out.push(d.clone());
            i += 2;
            continue;
        }
        if rng.next() >= plan.loss {
            out.push(d.clone());
            if rng.next() < plan.duplicate {
                out.push(d.clone());
            }
        }
        if rng.next() < plan.garbage {
            let n = 1 + (rng.next() * 200.0) as usize;
            out.push((0..n).map(|_| (rng.next() * 256.0) as u8).collect());
        }
        if rng.next() < plan.empty {
            out.push(Vec::new());
        }
        if plan.big > 0 && rng.next() < plan.big_p {
            out.push(vec![b'/'; plan.big]);
        }
        i += 1;
    }
    out
}
