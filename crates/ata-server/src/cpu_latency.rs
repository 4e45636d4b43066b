//! Holding the CPUs' wake-up latency down while serving (Linux PM QoS, `/dev/cpu_dma_latency`).
//!
//! Each step wakes threads that were waiting: the middleware when the controller's frame
//! arrives, the policy when the middleware forwards it, each again for the reply. A CPU with
//! nothing to run enters an idle state, and waking it costs that state's exit latency; on a
//! virtual machine whose idle CPUs halt (the guest's `haltpoll` driver with
//! `guest_halt_poll_ns = 0`, as on the 2-vCPU VM the benchmarks run on) every halt exits to the
//! host, and a wake-up costs tens of µs. A process holding a limit in `/dev/cpu_dma_latency`
//! keeps every CPU out of idle states slower than the limit for as long as it keeps the file
//! open (at 0, idle CPUs poll instead of halting), the way `tuned`'s latency profiles and
//! real-time control loops do. It costs power: idle CPUs stay busy.

use std::fs::{File, OpenOptions};
use std::io::{Read, Write};
use std::path::{Path, PathBuf};

/// The Linux device through which a process limits the CPUs' wake-up latency.
pub const CPU_LATENCY_DEVICE: &str = "/dev/cpu_dma_latency";

/// Highest limit `cpu_wakeup_latency_us` accepts, µs (no CPU idle state takes longer to
/// leave).
pub const MAX_CPU_WAKEUP_LATENCY_US: u32 = 1_000_000;

/// Checks `limit_us` against [`MAX_CPU_WAKEUP_LATENCY_US`] (the error names
/// `cpu_wakeup_latency_us`).
pub fn check_limit(limit_us: u32) -> anyhow::Result<()> {
    if limit_us > MAX_CPU_WAKEUP_LATENCY_US {
        anyhow::bail!(
            "cpu_wakeup_latency_us: must be <= {MAX_CPU_WAKEUP_LATENCY_US}, got {limit_us}"
        );
    }
    Ok(())
}

/// A limit on how long an idle CPU may take to wake, in force while this value lives: the
/// open PM QoS request. Dropping it closes the device, which withdraws the request.
#[derive(Debug)]
pub struct CpuWakeupLatency {
    device: PathBuf,
    limit_us: u32,
    _request: File,
}

impl CpuWakeupLatency {
    /// Holds the CPUs' wake-up latency at most `limit_us` through [`CPU_LATENCY_DEVICE`].
    pub fn hold(limit_us: u32) -> anyhow::Result<Self> {
        Self::hold_at(Path::new(CPU_LATENCY_DEVICE), limit_us)
    }

    /// Holds the limit through `device` (a PM QoS device such as [`CPU_LATENCY_DEVICE`]):
    /// writes `limit_us` as the native-endian 32-bit integer the kernel reads, and keeps the
    /// file open. Errors name `cpu_wakeup_latency_us`, the device and what to do.
    pub fn hold_at(device: &Path, limit_us: u32) -> anyhow::Result<Self> {
        check_limit(limit_us)?;
        let failed = |what: &str, e: std::io::Error| {
            anyhow::anyhow!(
                "cpu_wakeup_latency_us: cannot hold the CPUs' wake-up latency at {limit_us} µs: \
                 {what} {}: {e}; it needs write access to that device (root, or in a container \
                 the device passed in and a user that may write it), or leave \
                 cpu_wakeup_latency_us unset",
                device.display()
            )
        };
        let mut request =
            OpenOptions::new().write(true).open(device).map_err(|e| failed("opening", e))?;
        // The kernel takes a 4-byte write as a binary s32; `limit_us` fits, as checked above.
        let value = limit_us as i32;
        request.write_all(&value.to_ne_bytes()).map_err(|e| failed("writing", e))?;
        Ok(Self { device: device.to_owned(), limit_us, _request: request })
    }

    /// The limit this request holds, µs.
    pub fn limit_us(&self) -> u32 {
        self.limit_us
    }

    /// The limit in force across every process's request, µs, as the device reports it (the
    /// lowest one held; the kernel's default, 2 000 000 000, when none is).
    pub fn in_force_us(&self) -> std::io::Result<i32> {
        let mut value = [0u8; 4];
        File::open(&self.device)?.read_exact(&mut value)?;
        Ok(i32::from_ne_bytes(value))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn writes_the_limit_as_the_kernel_reads_it_and_keeps_the_request_open() {
        let dir = tempfile::tempdir().unwrap();
        let device = dir.path().join("cpu_dma_latency");
        std::fs::write(&device, b"").unwrap();
        let held = CpuWakeupLatency::hold_at(&device, 25).unwrap();
        assert_eq!(held.limit_us(), 25);
        assert_eq!(std::fs::read(&device).unwrap(), 25i32.to_ne_bytes());
        assert_eq!(held.in_force_us().unwrap(), 25);
    }

    #[test]
    fn errors_name_the_setting_the_device_and_the_limit() {
        let dir = tempfile::tempdir().unwrap();
        let missing = dir.path().join("no-such-device");
        let e = CpuWakeupLatency::hold_at(&missing, 0).unwrap_err().to_string();
        assert!(e.starts_with("cpu_wakeup_latency_us: cannot hold"), "{e}");
        assert!(e.contains(&missing.display().to_string()), "{e}");
        assert!(e.contains("leave cpu_wakeup_latency_us unset"), "{e}");
        let device = dir.path().join("cpu_dma_latency");
        std::fs::write(&device, b"").unwrap();
        let e = CpuWakeupLatency::hold_at(&device, MAX_CPU_WAKEUP_LATENCY_US + 1).unwrap_err();
        assert_eq!(e.to_string(), "cpu_wakeup_latency_us: must be <= 1000000, got 1000001");
        assert_eq!(std::fs::read(&device).unwrap(), b"", "nothing written past the limit");
    }

    #[test]
    fn holds_the_real_device_when_this_process_may() {
        // As root on Linux (CI's containers) the kernel must then report the limit in force;
        // elsewhere the request is refused with the error above.
        match CpuWakeupLatency::hold(0) {
            Ok(held) => assert_eq!(held.in_force_us().unwrap(), 0),
            Err(e) => assert!(e.to_string().contains(CPU_LATENCY_DEVICE), "{e}"),
        }
    }
}
