//! Finding and loading the ONNX Runtime shared library (once per process).

use std::ffi::OsString;
use std::path::{Path, PathBuf};
use std::sync::{Mutex, OnceLock};

use ort::environment::Environment;

use crate::LoadError;

/// The environment variable naming the ONNX Runtime library (the same one `ort` reads).
pub const ORT_LIBRARY_ENV: &str = "ORT_DYLIB_PATH";

/// The ONNX Runtime release this crate is built and tested against (PyPI `onnxruntime`).
pub const ORT_VERSION: &str = "1.23.2";

/// Where [`find_library`] looks, in order. [`LibrarySearch::from_process`] fills it from the
/// process (environment, working directory, executable); tests build their own.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct LibrarySearch {
    /// 1. An explicit path (configuration): used as is, must exist.
    pub explicit: Option<PathBuf>,
    /// 2. The value of `ORT_DYLIB_PATH`: used as is, must exist.
    pub env: Option<OsString>,
    /// 3. `$VIRTUAL_ENV`: its `site-packages/onnxruntime/capi/` is searched.
    pub virtual_env: Option<PathBuf>,
    /// 4. Folders whose `.venv` (in the folder itself or any parent) is searched the same way:
    ///    the working directory, then the executable's folder.
    pub roots: Vec<PathBuf>,
}

impl LibrarySearch {
    /// The search for this process, with `explicit` from the configuration.
    pub fn from_process(explicit: Option<&Path>) -> Self {
        let env = std::env::var_os(ORT_LIBRARY_ENV).filter(|v| !v.is_empty());
        let virtual_env =
            std::env::var_os("VIRTUAL_ENV").filter(|v| !v.is_empty()).map(PathBuf::from);
        let mut roots = Vec::new();
        if let Ok(cwd) = std::env::current_dir() {
            roots.push(cwd);
        }
        if let Some(dir) =
            std::env::current_exe().ok().and_then(|e| e.parent().map(Path::to_path_buf))
        {
            roots.push(dir);
        }
        Self { explicit: explicit.map(Path::to_path_buf), env, virtual_env, roots }
    }
}

/// How the library was found.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum LibrarySource {
    /// The configured path.
    Explicit,
    /// `ORT_DYLIB_PATH`.
    Env,
    /// The onnxruntime wheel of this Python environment.
    Wheel(PathBuf),
}

/// Finds the ONNX Runtime library: explicit path > `ORT_DYLIB_PATH` > `$VIRTUAL_ENV` >
/// `.venv` in the working directory or a parent of it > `.venv` above the executable. The
/// first two must name an existing file; the last three look for the PyPI wheel's
/// `lib/python3*/site-packages/onnxruntime/capi/libonnxruntime.so*` (or `.dylib`,
/// `Lib/site-packages/.../onnxruntime.dll`).
pub fn find_library(search: &LibrarySearch) -> Result<(PathBuf, LibrarySource), LoadError> {
    if let Some(p) = &search.explicit {
        return existing(p, "the configured library path").map(|p| (p, LibrarySource::Explicit));
    }
    if let Some(v) = &search.env {
        let p = PathBuf::from(v);
        return existing(&p, ORT_LIBRARY_ENV).map(|p| (p, LibrarySource::Env));
    }
    let mut venvs: Vec<PathBuf> = Vec::new();
    if let Some(v) = &search.virtual_env {
        venvs.push(v.clone());
    }
    for root in &search.roots {
        for dir in root.ancestors() {
            let v = dir.join(".venv");
            if v.is_dir() && !venvs.contains(&v) {
                venvs.push(v);
            }
        }
    }
    for venv in &venvs {
        if let Some(lib) = wheel_library(venv) {
            return Ok((lib, LibrarySource::Wheel(venv.clone())));
        }
    }
    let looked = if venvs.is_empty() {
        "no Python environment found ($VIRTUAL_ENV unset, no .venv in the working directory, \
         its parents or above the executable)"
            .to_string()
    } else {
        let list: Vec<String> = venvs.iter().map(|v| v.display().to_string()).collect();
        format!("no onnxruntime wheel in {}", list.join(", "))
    };
    Err(LoadError::Library(format!(
        "not found: {ORT_LIBRARY_ENV} is unset and {looked}. Install it with \
         `.venv/bin/pip install onnxruntime=={ORT_VERSION}` (scripts/setup.sh does), or point \
         {ORT_LIBRARY_ENV} (or the backend's library path) at \
         .../site-packages/onnxruntime/capi/libonnxruntime.so.{ORT_VERSION}"
    )))
}

fn existing(p: &Path, what: &str) -> Result<PathBuf, LoadError> {
    if p.is_file() {
        Ok(p.to_path_buf())
    } else if p.exists() {
        Err(LoadError::Library(format!(
            "{} (from {what}) is not a file; it must name libonnxruntime.so.{ORT_VERSION} itself",
            p.display()
        )))
    } else {
        Err(LoadError::Library(format!(
            "{} (from {what}) does not exist; install the onnxruntime=={ORT_VERSION} wheel \
             (scripts/setup.sh) and use its onnxruntime/capi/libonnxruntime.so.{ORT_VERSION}",
            p.display()
        )))
    }
}

/// The runtime library inside a virtual environment's onnxruntime wheel, if any.
fn wheel_library(venv: &Path) -> Option<PathBuf> {
    let mut capis = Vec::new();
    for lib in ["lib", "lib64"] {
        for entry in read_sorted(&venv.join(lib)) {
            let is_python = entry
                .file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.starts_with("python3"));
            if is_python {
                capis.push(entry.join("site-packages").join("onnxruntime").join("capi"));
            }
        }
    }
    capis.push(venv.join("Lib").join("site-packages").join("onnxruntime").join("capi"));
    capis.iter().find_map(|capi| {
        let files = read_sorted(capi);
        let pick = |f: &dyn Fn(&str) -> bool| {
            files
                .iter()
                .rev()
                .find(|p| p.file_name().and_then(|n| n.to_str()).is_some_and(f))
                .cloned()
        };
        // Prefer the versioned file (the wheel ships only that one on Linux).
        pick(&|n| {
            n.starts_with("libonnxruntime.so.")
                || (n.starts_with("libonnxruntime.") && n.ends_with(".dylib"))
        })
        .or_else(|| pick(&|n| n == "libonnxruntime.so" || n == "onnxruntime.dll"))
    })
}

fn read_sorted(dir: &Path) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .map(|rd| rd.filter_map(|e| e.ok().map(|e| e.path())).collect())
        .unwrap_or_default();
    v.sort();
    v
}

struct Loaded {
    path: PathBuf,
    environment: Environment,
}

static LOADED: OnceLock<Loaded> = OnceLock::new();
static LOADING: Mutex<()> = Mutex::new(());

/// The process-wide ONNX Runtime environment, loading the library found by `search` on the
/// first call. Later calls that find a different library fail: one process holds one
/// ONNX Runtime. [`crate::OnnxBackend::load`] calls it; it is public for tools that open
/// their own sessions (the benchmark's raw-runtime baseline).
pub fn ort_environment(search: &LibrarySearch) -> Result<&'static Environment, LoadError> {
    let (path, source) = find_library(search)?;
    let canonical = std::fs::canonicalize(&path).unwrap_or_else(|_| path.clone());
    let _guard = LOADING.lock().unwrap_or_else(|e| e.into_inner());
    if let Some(l) = LOADED.get() {
        if l.path != canonical {
            return Err(LoadError::Library(format!(
                "ONNX Runtime is already loaded from {} in this process; cannot also load {}",
                l.path.display(),
                canonical.display()
            )));
        }
        return Ok(&l.environment);
    }
    let builder = ort::init_from(&canonical).map_err(|e| {
        LoadError::Library(format!(
            "{} could not be loaded: {e} (expected ONNX Runtime {ORT_VERSION} from the PyPI \
             onnxruntime wheel)",
            canonical.display()
        ))
    })?;
    let environment =
        builder.with_name("ata").with_telemetry(false).build().map_err(|e| {
            LoadError::Library(format!("creating the ONNX Runtime environment: {e}"))
        })?;
    tracing::info!(path = %canonical.display(), ?source, "loaded ONNX Runtime");
    let loaded = LOADED.get_or_init(|| Loaded { path: canonical, environment });
    Ok(&loaded.environment)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn touch(p: &Path) {
        std::fs::create_dir_all(p.parent().unwrap()).unwrap();
        std::fs::write(p, b"").unwrap();
    }

    #[test]
    fn explicit_and_env_paths_must_exist() {
        let dir = tempfile::tempdir().unwrap();
        let lib = dir.path().join("libonnxruntime.so.1.23.2");
        touch(&lib);
        let s = LibrarySearch { explicit: Some(lib.clone()), ..Default::default() };
        assert_eq!(find_library(&s).unwrap(), (lib.clone(), LibrarySource::Explicit));
        let missing = dir.path().join("nope.so");
        let s = LibrarySearch {
            explicit: Some(missing.clone()),
            env: Some(lib.clone().into()),
            ..Default::default()
        };
        let e = find_library(&s).unwrap_err().to_string();
        assert!(e.contains("nope.so") && e.contains("does not exist"), "{e}");
        let s = LibrarySearch { env: Some(missing.into()), ..Default::default() };
        let e = find_library(&s).unwrap_err().to_string();
        assert!(e.contains(ORT_LIBRARY_ENV), "{e}");
        let s = LibrarySearch { env: Some(dir.path().into()), ..Default::default() };
        assert!(find_library(&s).unwrap_err().to_string().contains("not a file"));
    }

    #[test]
    fn wheel_is_found_in_a_parent_venv() {
        let dir = tempfile::tempdir().unwrap();
        let capi = dir.path().join(".venv/lib/python3.11/site-packages/onnxruntime/capi");
        touch(&capi.join("libonnxruntime_providers_shared.so"));
        touch(&capi.join("libonnxruntime.so.1.23.2"));
        let nested = dir.path().join("crates/x");
        std::fs::create_dir_all(&nested).unwrap();
        let s = LibrarySearch { roots: vec![nested], ..Default::default() };
        let (p, src) = find_library(&s).unwrap();
        assert_eq!(p, capi.join("libonnxruntime.so.1.23.2"));
        assert_eq!(src, LibrarySource::Wheel(dir.path().join(".venv")));
    }

    #[test]
    fn not_found_says_how_to_install() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::create_dir_all(dir.path().join(".venv/lib/python3.11/site-packages")).unwrap();
        let s = LibrarySearch { roots: vec![dir.path().into()], ..Default::default() };
        let e = find_library(&s).unwrap_err().to_string();
        assert!(e.contains("pip install onnxruntime==1.23.2"), "{e}");
        assert!(e.contains("no onnxruntime wheel in"), "{e}");
        assert!(e.contains(ORT_LIBRARY_ENV), "{e}");
    }
}
