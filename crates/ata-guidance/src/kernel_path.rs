//! Which compiled family of row kernels runs: AVX-512, AVX2 or the portable baseline.

use std::sync::atomic::{AtomicU8, Ordering};

use crate::GuidanceError;

/// A family of compiled row kernels. Every guidance function runs on one of them; by default the
/// best one this CPU supports ([`KernelPath::current`]). All paths give results within the same
/// documented bound of the exact blend (0.5 + 0.03 of a level); a test runs each on the CPUs
/// that can execute it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum KernelPath {
    /// AVX-512 F + BW + VL with AVX2 and FMA (Intel Xeon since Skylake-SP, AMD since Zen 4).
    Avx512,
    /// AVX2 with FMA (Intel since Haswell, AMD since Zen 1).
    Avx2,
    /// No explicit SIMD: what the compiler makes of the portable code for the build target.
    Baseline,
}

/// The process-wide choice: 0 = not chosen (the best supported), else `1 + index in ALL`.
static CHOSEN: AtomicU8 = AtomicU8::new(0);

impl KernelPath {
    /// Every path, fastest first.
    pub const ALL: [KernelPath; 3] = [KernelPath::Avx512, KernelPath::Avx2, KernelPath::Baseline];

    /// The name used on the command line and in logs: `avx512`, `avx2` or `baseline`.
    pub fn name(self) -> &'static str {
        match self {
            KernelPath::Avx512 => "avx512",
            KernelPath::Avx2 => "avx2",
            KernelPath::Baseline => "baseline",
        }
    }

    /// The path named `name` (see [`Self::name`]), if this CPU can run it.
    pub fn from_name(name: &str) -> Result<Self, GuidanceError> {
        let path = Self::ALL.into_iter().find(|p| p.name() == name).ok_or_else(|| {
            GuidanceError::new(
                "kernel_path",
                format!("unknown kernel path {name:?}: expected avx512, avx2 or baseline"),
            )
        })?;
        path.require_supported()
    }

    /// Whether this CPU can execute the path.
    pub fn is_supported(self) -> bool {
        match self {
            KernelPath::Baseline => true,
            #[cfg(target_arch = "x86_64")]
            KernelPath::Avx2 => {
                std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma")
            }
            #[cfg(target_arch = "x86_64")]
            KernelPath::Avx512 => {
                KernelPath::Avx2.is_supported()
                    && std::is_x86_feature_detected!("avx512f")
                    && std::is_x86_feature_detected!("avx512bw")
                    && std::is_x86_feature_detected!("avx512vl")
            }
            #[cfg(not(target_arch = "x86_64"))]
            _ => false,
        }
    }

    /// `self`, or an error naming the path and what the CPU lacks.
    pub fn require_supported(self) -> Result<Self, GuidanceError> {
        if self.is_supported() {
            Ok(self)
        } else {
            Err(GuidanceError::new(
                "kernel_path",
                format!("this CPU cannot run the {} kernels", self.name()),
            ))
        }
    }

    /// The paths this CPU can execute, fastest first.
    pub fn supported() -> impl Iterator<Item = KernelPath> {
        Self::ALL.into_iter().filter(|p| p.is_supported())
    }

    /// The fastest path this CPU can execute.
    pub fn best_supported() -> Self {
        Self::supported().next().unwrap_or(KernelPath::Baseline)
    }

    /// The path the guidance functions use: the one set by [`Self::set_current`], else the
    /// fastest this CPU supports.
    pub fn current() -> Self {
        match CHOSEN.load(Ordering::Relaxed) {
            0 => Self::best_supported(),
            i => Self::ALL[usize::from(i - 1)],
        }
    }

    /// Makes `path` the process-wide default (for example from a command-line flag), if this
    /// CPU can run it. Maskers already built keep their path.
    pub fn set_current(path: KernelPath) -> Result<(), GuidanceError> {
        path.require_supported()?;
        let index = Self::ALL.iter().position(|&p| p == path).unwrap_or(0);
        CHOSEN.store(index as u8 + 1, Ordering::Relaxed);
        Ok(())
    }
}

impl std::fmt::Display for KernelPath {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip_and_baseline_is_always_supported() {
        assert!(KernelPath::Baseline.is_supported());
        for path in KernelPath::supported() {
            assert_eq!(KernelPath::from_name(path.name()).ok(), Some(path));
        }
        let err = KernelPath::from_name("sse9").unwrap_err().to_string();
        assert!(err.contains("kernel_path") && err.contains("sse9"), "{err}");
        assert_eq!(KernelPath::best_supported(), KernelPath::supported().next().unwrap());
    }

    /// Under an emulated CPU (scripts/test-kernels-emulated.sh) the detection picks its path.
    #[test]
    fn detects_the_expected_path() {
        if let Ok(expected) = std::env::var("ATA_EXPECT_KERNEL_PATH") {
            assert_eq!(KernelPath::best_supported().name(), expected);
            let unsupported: Vec<_> =
                KernelPath::ALL.iter().filter(|p| !p.is_supported()).collect();
            for path in unsupported {
                assert!(KernelPath::from_name(path.name()).is_err(), "{path} accepted");
            }
        }
    }
}
