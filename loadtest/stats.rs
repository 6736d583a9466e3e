//! Latency percentiles, error counts and recognition accuracy of one load phase.

use std::collections::BTreeMap;
use std::time::Duration;

use serde::Serialize;

/// How one answer compares with the place the query image was rendered from.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Outcome {
    /// `status: match` with the right place.
    Correct,
    /// `status: match` with another place.
    Wrong,
    /// `status: unknown`.
    Unknown,
    /// Not a 200 or an unreadable body.
    Error,
}

/// One finished request.
#[derive(Clone, Debug)]
pub struct Sample {
    pub latency: Duration,
    /// HTTP status, or 0 for a transport error (connection refused, client timeout).
    pub status: u16,
    pub outcome: Outcome,
    /// The top-ranked place (`place` or `closest`) was the right one, accepted or not.
    pub closest_correct: bool,
    /// Server-side (total, decode + describe, match) times reported in the answer (ms), if any.
    pub server_ms: Option<(f64, f64, f64)>,
    /// The answer's `timing.rerank` (the second stage that ran) and `timing.rerank_ms`.
    pub rerank: Option<(String, f64)>,
}

/// Latency figures in milliseconds.
#[derive(Serialize, Debug, Clone, Default)]
pub struct Latency {
    pub mean: f64,
    pub p50: f64,
    pub p95: f64,
    pub p99: f64,
    pub max: f64,
}

impl Latency {
    /// Nearest-rank percentiles of `values_ms` (any order).
    pub fn of(values_ms: &mut [f64]) -> Latency {
        if values_ms.is_empty() {
            return Latency::default();
        }
        values_ms.sort_by(f64::total_cmp);
        let rank = |q: f64| {
            let n = values_ms.len();
            let index = ((q * n as f64).ceil() as usize).clamp(1, n) - 1;
            values_ms[index]
        };
        Latency {
            mean: values_ms.iter().sum::<f64>() / values_ms.len() as f64,
            p50: rank(0.50),
            p95: rank(0.95),
            p99: rank(0.99),
            max: values_ms[values_ms.len() - 1],
        }
    }
}

/// The summary of a phase.
#[derive(Serialize, Debug, Clone, Default)]
pub struct PhaseReport {
    pub name: String,
    pub concurrency: usize,
    pub requests: usize,
    pub wall_s: f64,
    pub queries_per_s: f64,
    /// Client-side latency (send to full body read).
    pub latency_ms: Latency,
    /// Server-reported total time of the 200 answers.
    pub server_latency_ms: Latency,
    /// Server-reported JPEG decode + descriptor time of the 200 answers.
    pub server_decode_ms: Latency,
    /// Server-reported index scan + decision time of the 200 answers.
    pub server_match_ms: Latency,
    /// Server-reported second-stage time (inside the match time) of the 200 answers.
    pub server_rerank_ms: Latency,
    /// The 200 answers by the second stage that ran (`timing.rerank`).
    pub rerank_counts: BTreeMap<String, usize>,
    /// Requests by HTTP status ("0" = transport error).
    pub status_counts: BTreeMap<String, usize>,
    pub errors: usize,
    pub correct: usize,
    pub wrong: usize,
    pub unknown: usize,
    /// correct / requests answered 200.
    pub accuracy: f64,
    /// Answers whose top-ranked place was right, accepted or not, / requests answered 200.
    pub top1_accuracy: f64,
    /// `/proc/loadavg` (1, 5, 15 min) when the phase ended.
    pub load_average: [f64; 3],
}

impl PhaseReport {
    /// Summarises `samples` collected over `wall`.
    pub fn new(name: &str, concurrency: usize, samples: &[Sample], wall: Duration) -> PhaseReport {
        let mut latencies: Vec<f64> = samples
            .iter()
            .map(|s| s.latency.as_secs_f64() * 1000.0)
            .collect();
        let mut server: Vec<f64> = samples
            .iter()
            .filter_map(|s| s.server_ms.map(|t| t.0))
            .collect();
        let mut decode: Vec<f64> = samples
            .iter()
            .filter_map(|s| s.server_ms.map(|t| t.1))
            .collect();
        let mut matching: Vec<f64> = samples
            .iter()
            .filter_map(|s| s.server_ms.map(|t| t.2))
            .collect();
        let mut reranking: Vec<f64> = samples
            .iter()
            .filter_map(|s| s.rerank.as_ref().map(|r| r.1))
            .collect();
        let mut rerank_counts = BTreeMap::new();
        for (mode, _) in samples.iter().filter_map(|s| s.rerank.as_ref()) {
            *rerank_counts.entry(mode.clone()).or_insert(0) += 1;
        }
        let mut status_counts = BTreeMap::new();
        for s in samples {
            *status_counts.entry(s.status.to_string()).or_insert(0) += 1;
        }
        let count = |o: Outcome| samples.iter().filter(|s| s.outcome == o).count();
        let answered = samples.iter().filter(|s| s.status == 200).count();
        let ratio = |n: usize| {
            if answered == 0 {
                0.0
            } else {
                n as f64 / answered as f64
            }
        };
        let correct = count(Outcome::Correct);
        let wall_s = wall.as_secs_f64();
        PhaseReport {
            name: name.to_string(),
            concurrency,
            requests: samples.len(),
            wall_s,
            queries_per_s: if wall_s > 0.0 {
                samples.len() as f64 / wall_s
            } else {
                0.0
            },
            latency_ms: Latency::of(&mut latencies),
            server_latency_ms: Latency::of(&mut server),
            server_decode_ms: Latency::of(&mut decode),
            server_match_ms: Latency::of(&mut matching),
            server_rerank_ms: Latency::of(&mut reranking),
            rerank_counts,
            status_counts,
            errors: count(Outcome::Error),
            correct,
            wrong: count(Outcome::Wrong),
            unknown: count(Outcome::Unknown),
            accuracy: ratio(correct),
            top1_accuracy: ratio(samples.iter().filter(|s| s.closest_correct).count()),
            load_average: load_average(),
        }
    }

    /// One human-readable block.
    pub fn print(&self) {
        let l = &self.latency_ms;
        let s = &self.server_latency_ms;
        println!(
            "[{}] {} requests in {:.1} s at concurrency {} -> {:.1} queries/s",
            self.name, self.requests, self.wall_s, self.concurrency, self.queries_per_s
        );
        println!(
            "  latency ms (client): p50 {:.1}  p95 {:.1}  p99 {:.1}  max {:.1}  mean {:.1}",
            l.p50, l.p95, l.p99, l.max, l.mean
        );
        println!(
            "  latency ms (server total): p50 {:.1}  p95 {:.1}  p99 {:.1}  max {:.1}",
            s.p50, s.p95, s.p99, s.max
        );
        println!(
            "  server split ms: decode+describe p50 {:.1} p99 {:.1}; match p50 {:.1} p99 {:.1}",
            self.server_decode_ms.p50,
            self.server_decode_ms.p99,
            self.server_match_ms.p50,
            self.server_match_ms.p99
        );
        println!(
            "  second stage: {:?}; rerank ms p50 {:.2} p99 {:.2}",
            self.rerank_counts, self.server_rerank_ms.p50, self.server_rerank_ms.p99
        );
        println!(
            "  status {:?}; errors {}; answers: {} correct, {} wrong, {} unknown (accuracy {:.3}, top-1 {:.3})",
            self.status_counts,
            self.errors,
            self.correct,
            self.wrong,
            self.unknown,
            self.accuracy,
            self.top1_accuracy
        );
        println!(
            "  load average {:.2} {:.2} {:.2}",
            self.load_average[0], self.load_average[1], self.load_average[2]
        );
    }
}

/// The 1/5/15-minute load averages, zeros if `/proc/loadavg` is unreadable.
pub fn load_average() -> [f64; 3] {
    let text = std::fs::read_to_string("/proc/loadavg").unwrap_or_default();
    let mut out = [0.0; 3];
    for (slot, word) in out.iter_mut().zip(text.split_whitespace()) {
        *slot = word.parse().unwrap_or(0.0);
    }
    out
}

/// Resident memory of this process at one point of the run.
#[derive(Serialize, Debug, Clone)]
pub struct MemorySample {
    pub after: String,
    /// `VmRSS`: resident now.
    pub resident_kb: u64,
    /// `VmHWM`: the most resident so far.
    pub peak_kb: u64,
}

impl MemorySample {
    /// The sample now, or `None` where `/proc/self/status` does not say (not Linux).
    pub fn now(after: &str) -> Option<Self> {
        let status = std::fs::read_to_string("/proc/self/status").ok()?;
        let field = |name: &str| -> Option<u64> {
            let line = status.lines().find(|l| l.starts_with(name))?;
            line[name.len()..].split_whitespace().next()?.parse().ok()
        };
        Some(MemorySample {
            after: after.to_string(),
            resident_kb: field("VmRSS:")?,
            peak_kb: field("VmHWM:")?,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nearest_rank_percentiles() {
        let mut v: Vec<f64> = (1..=100).map(f64::from).collect();
        v.reverse();
        let l = Latency::of(&mut v);
        assert_eq!((l.p50, l.p95, l.p99, l.max), (50.0, 95.0, 99.0, 100.0));
        assert_eq!(Latency::of(&mut []).max, 0.0);
    }

    #[test]
    fn memory_samples_read_this_process() {
        let Some(before) = MemorySample::now("start") else {
            return; // no /proc: not Linux
        };
        // black_box: an optimised build would otherwise never allocate what it never reads.
        let ballast = std::hint::black_box(vec![1u8; 64 << 20]);
        let after = MemorySample::now("ballast").expect("read once already");
        assert!(before.resident_kb > 0 && before.resident_kb <= before.peak_kb);
        assert!(
            after.peak_kb >= before.peak_kb + (60 << 10),
            "{before:?} -> {after:?}"
        );
        drop(ballast);
    }
}
