//! What one cross-process hop costs on this host, before any protocol: a blocking round trip
//! over a Unix-domain socket between two processes (64 bytes or a 224×224 RGB frame out, 80
//! bytes back), with a pause between calls as a controller's step leaves one, the two
//! processes on different CPUs and then on the same one.
//!
//! `cargo run --release -p ata-backend-ipc --example socket_round_trip`
//!
//! Environment: `ROUND_TRIPS` (default 5000 per series), `PAUSE_US` (between calls, default
//! 200; the client spins, so its CPU stays busy as a controller's would).

use std::io::{Read, Write};
use std::os::unix::net::{UnixListener, UnixStream};
use std::time::{Duration, Instant};

type Result<T> = std::result::Result<T, Box<dyn std::error::Error>>;

fn env_or(name: &str, default: u64) -> u64 {
    std::env::var(name).ok().and_then(|v| v.parse().ok()).unwrap_or(default)
}

fn pin(cpu: usize) -> Result<()> {
    if !core_affinity::set_for_current(core_affinity::CoreId { id: cpu }) {
        return Err(format!("could not pin to CPU {cpu}").into());
    }
    Ok(())
}

/// The echo side: reads a length-prefixed message, answers 80 bytes.
fn serve(path: &str, cpu: usize) -> Result<()> {
    pin(cpu)?;
    let listener = UnixListener::bind(path)?;
    let (mut s, _) = listener.accept()?;
    let mut len = [0u8; 4];
    let mut buf = vec![0u8; 1 << 20];
    while s.read_exact(&mut len).is_ok() {
        let n = (u32::from_le_bytes(len) as usize).min(buf.len());
        s.read_exact(&mut buf[..n])?;
        s.write_all(&[1u8; 80])?;
    }
    Ok(())
}

fn series(server_cpu: usize, client_cpu: usize, trips: usize, pause: Duration) -> Result<()> {
    let dir = std::env::temp_dir().join(format!("ata-round-trip-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let path = dir.join("echo.sock");
    let path_s = path.to_str().ok_or("temp dir is not UTF-8")?;
    let exe = std::env::current_exe()?;
    let mut child =
        std::process::Command::new(exe).args(["serve", path_s, &server_cpu.to_string()]).spawn()?;
    let start = Instant::now();
    let mut stream = loop {
        match UnixStream::connect(&path) {
            Ok(s) => break s,
            Err(e) if start.elapsed() > Duration::from_secs(5) => {
                let _ = child.kill();
                return Err(format!("echo server on CPU {server_cpu} did not start: {e}").into());
            }
            Err(_) => std::thread::sleep(Duration::from_millis(10)),
        }
    };
    pin(client_cpu)?;
    for size in [64usize, 224 * 224 * 3] {
        let payload = vec![7u8; size];
        let mut reply = [0u8; 80];
        let mut t = Vec::with_capacity(trips);
        for i in 0..trips + trips / 5 {
            let t0 = Instant::now();
            stream.write_all(&(size as u32).to_le_bytes())?;
            stream.write_all(&payload)?;
            stream.read_exact(&mut reply)?;
            if i >= trips / 5 {
                t.push(t0.elapsed().as_secs_f64() * 1e6);
            }
            let p = Instant::now();
            while p.elapsed() < pause {
                std::hint::spin_loop();
            }
        }
        t.sort_by(f64::total_cmp);
        println!(
            "  server CPU {server_cpu}, client CPU {client_cpu}, {size:>6} B out: p50 {:7.1} us   p99 {:7.1} us",
            t[t.len() / 2],
            t[t.len() * 99 / 100]
        );
    }
    drop(stream);
    child.wait()?;
    let _ = std::fs::remove_dir_all(&dir);
    Ok(())
}

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().collect();
    if let [_, cmd, path, cpu] = args.as_slice()
        && cmd == "serve"
    {
        return serve(path, cpu.parse()?);
    }
    let cpus = core_affinity::get_core_ids().map_or(0, |c| c.len());
    if cpus < 2 {
        return Err("needs 2 CPUs".into());
    }
    let trips = env_or("ROUND_TRIPS", 5000) as usize;
    let pause = Duration::from_micros(env_or("PAUSE_US", 200));
    println!("blocking round trips over a Unix socket, {trips} each, {pause:?} between calls:");
    series(1, 0, trips, pause)?;
    series(1, 1, trips, pause)?;
    Ok(())
}
