//! The authors' pretrained models by name: `KITTI_MR_640_192`, `KITTI_HR_1024_320` and
//! `CityScapes_512_192` each resolve to their unzipped folder in a cache, fetched on first use
//! from the address the authors publish the archive at (the `fetch` feature).
//!
//! The cache is `$MANYDEPTH_HOME`, else the platform's cache folder (`~/.cache/manydepth` on
//! Linux). `MANYDEPTH_WEIGHTS_URL` replaces the base of the archives' address (a mirror, a
//! proxy), the archive keeping its published file name. A fetch is atomic: the archive is
//! downloaded to a partial file (resumed with an HTTP range request where the server allows
//! it), checked for the networks, every tensor loaded, and only then moved into place; the
//! partial file is locked, so that a second process fetching the same name waits and then finds
//! it in place. The weights carry the authors' licence (Niantic's non-commercial licence).

use std::path::{Path, PathBuf};

use crate::error::{Error, Result};

/// The variable that replaces the base of the archives' address.
pub const URL_VARIABLE: &str = "MANYDEPTH_WEIGHTS_URL";

/// The variable that names the cache folder.
pub const HOME_VARIABLE: &str = "MANYDEPTH_HOME";

/// Where the authors publish their archives.
pub(crate) const PUBLISHED_BASE_URL: &str =
    "https://storage.googleapis.com/niantic-lon-static/research/manydepth/models";

/// The record of a fetch, kept beside the networks.
pub(crate) const RECORD_FILE: &str = "fetched.json";

/// One of the authors' pretrained models.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Published {
    /// Its name (the folder's in the cache).
    pub name: &'static str,
    /// The archive's file name at the published address.
    pub archive: &'static str,
    /// The network's input width.
    pub width: usize,
    /// Its input height.
    pub height: usize,
    /// Whether the archive holds the single-frame teacher (`mono_encoder`, `mono_depth`); the
    /// authors added it to the KITTI archives only.
    pub teacher: bool,
    /// What it was trained on.
    pub trained_on: &'static str,
}

/// The authors' models, as their README lists them.
pub const PUBLISHED: [Published; 3] = [
    Published {
        name: "KITTI_MR_640_192",
        archive: "KITTI_MR.zip",
        width: 640,
        height: 192,
        teacher: true,
        trained_on: "KITTI raw (eigen_zhou)",
    },
    Published {
        name: "KITTI_HR_1024_320",
        archive: "KITTI_HR.zip",
        width: 1024,
        height: 320,
        teacher: true,
        trained_on: "KITTI raw (eigen_zhou)",
    },
    Published {
        name: "CityScapes_512_192",
        archive: "CityScapes_MR.zip",
        width: 512,
        height: 192,
        teacher: false,
        trained_on: "Cityscapes (preprocessed triplets)",
    },
];

/// What a fetch recorded: where from, what it was.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Fetched {
    /// The model's name.
    pub name: String,
    /// The archive's address.
    pub url: String,
    /// The archive's SHA-256, hexadecimal.
    pub sha256: String,
    /// Its size in bytes.
    pub bytes: u64,
}

/// The cache folder: `$MANYDEPTH_HOME`, else the platform's cache folder's `manydepth`.
pub fn home() -> PathBuf {
    match std::env::var_os(HOME_VARIABLE) {
        Some(dir) if !dir.is_empty() => PathBuf::from(dir),
        _ => platform_cache()
            .unwrap_or_else(std::env::temp_dir)
            .join("manydepth"),
    }
}

/// The user's cache folder (`$XDG_CACHE_HOME`, else `~/.cache`; `~/Library/Caches` on macOS;
/// `%LOCALAPPDATA%` on Windows).
fn platform_cache() -> Option<PathBuf> {
    let var = |name: &str| {
        std::env::var_os(name)
            .filter(|v| !v.is_empty())
            .map(PathBuf::from)
    };
    if cfg!(windows) {
        return var("LOCALAPPDATA");
    }
    if cfg!(target_os = "macos") {
        return var("HOME").map(|h| h.join("Library/Caches"));
    }
    var("XDG_CACHE_HOME").or_else(|| var("HOME").map(|h| h.join(".cache")))
}

/// The base of the archives' address: `MANYDEPTH_WEIGHTS_URL`, else the published one.
pub fn base_url() -> String {
    match std::env::var(URL_VARIABLE) {
        Ok(url) if !url.trim().is_empty() => url.trim().trim_end_matches('/').to_string(),
        _ => PUBLISHED_BASE_URL.to_string(),
    }
}

impl Published {
    /// The model of a name; an unknown name is an error listing the known ones.
    pub fn by_name(name: &str) -> Result<&'static Published> {
        PUBLISHED
            .iter()
            .find(|m| m.name == name)
            .ok_or_else(|| Error::UnknownModel {
                name: name.to_string(),
                known: known_names(),
            })
    }

    /// The archive's address.
    pub fn url(&self) -> String {
        format!("{}/{}", base_url(), self.archive)
    }

    /// Its folder in the cache.
    pub fn folder(&self) -> PathBuf {
        home().join("models").join(self.name)
    }

    /// The record of its fetch, where it is in the cache.
    pub fn cached(&self) -> Option<Fetched> {
        let text = std::fs::read_to_string(self.folder().join(RECORD_FILE)).ok()?;
        serde_json::from_str(&text).ok()
    }

    /// The network files its archive must hold: the student's and the pose network's, and the
    /// teacher's where the authors published it.
    #[cfg(feature = "fetch")]
    pub(crate) fn networks(&self) -> Vec<&'static str> {
        use crate::checkpoint::Network::*;
        let teacher = [MonoEncoder, MonoDepth]
            .into_iter()
            .filter(|_| self.teacher);
        [Encoder, Depth, PoseEncoder, Pose]
            .into_iter()
            .chain(teacher)
            .map(crate::checkpoint::Network::stem)
            .collect()
    }

    /// The error for a fetch that failed: the address, and the folder to unzip it into by hand.
    fn failed(&self, problem: impl Into<String>) -> Error {
        Error::Fetch {
            url: self.url(),
            folder: self.folder(),
            problem: problem.into(),
        }
    }
}

/// The published model whose folder in the cache `dir` is, if any.
pub(crate) fn cached_at(dir: &Path) -> Option<&'static Published> {
    let dir = std::fs::canonicalize(dir).ok()?;
    PUBLISHED
        .iter()
        .find(|m| std::fs::canonicalize(m.folder()).is_ok_and(|f| f == dir))
}

/// The known names, comma-separated.
pub(crate) fn known_names() -> String {
    PUBLISHED.map(|m| m.name).join(", ")
}

/// What a `--model` argument names.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ModelRef<'a> {
    /// A model folder.
    Folder(&'a Path),
    /// One of the authors' models, by name.
    Published(&'static Published),
}

impl<'a> ModelRef<'a> {
    /// A folder where one exists at `spec`; else the published model of that name; else, for
    /// something that looks like a path, that (missing) folder; else an error listing the
    /// known names.
    pub fn of(spec: &'a Path) -> Result<ModelRef<'a>> {
        if spec.is_dir() {
            return Ok(ModelRef::Folder(spec));
        }
        let name = spec.to_str().unwrap_or_default();
        if let Ok(model) = Published::by_name(name) {
            return Ok(ModelRef::Published(model));
        }
        let looks_like_a_path = spec.components().count() > 1 || name.contains('.');
        if looks_like_a_path || name.is_empty() {
            return Ok(ModelRef::Folder(spec));
        }
        Err(Error::UnknownModel {
            name: name.to_string(),
            known: known_names(),
        })
    }
}

/// The folder of a model argument: the folder itself, or a published model's folder in the
/// cache, fetched first where it is not there yet (silently: a program that shows progress
/// fetches with [`fetch`] before).
pub(crate) fn resolve(spec: &Path) -> Result<PathBuf> {
    match ModelRef::of(spec)? {
        ModelRef::Folder(dir) => Ok(dir.to_path_buf()),
        ModelRef::Published(model) => {
            if model.cached().is_some() {
                return Ok(model.folder());
            }
            #[cfg(feature = "fetch")]
            {
                fetch::fetch(model, false, &mut |_| {})?;
                Ok(model.folder())
            }
            #[cfg(not(feature = "fetch"))]
            Err(model.failed("this build has no `fetch` feature"))
        }
    }
}

#[cfg(feature = "fetch")]
pub use fetch::{fetch, Transfer};

#[cfg(feature = "fetch")]
mod fetch {
    use std::fs::{File, OpenOptions};
    use std::io::{Read, Seek, Write};
    use std::path::{Path, PathBuf};
    use std::time::Duration;

    use sha2::{Digest, Sha256};

    use super::{Fetched, Published, RECORD_FILE};
    use crate::checkpoint::{load_model, LoadOptions, Need};
    use crate::error::{Error, Result};

    /// How a download goes, for a progress bar.
    #[derive(Debug, Clone, Copy, PartialEq, Eq)]
    pub enum Transfer {
        /// The archive's bytes so far, of its size where the server told it.
        Downloaded {
            /// Bytes in the partial file.
            bytes: u64,
            /// The archive's size.
            total: Option<u64>,
        },
        /// Downloaded: its networks are being checked.
        Checking,
    }

    /// Attempts per fetch: a body cut short is resumed from where it stopped.
    const ATTEMPTS: usize = 3;

    /// Fetches a published model into the cache (again with `force`, replacing what is there),
    /// reporting the download to `progress`; returns what was fetched. Where another process
    /// fetches the same name, this one waits for it and returns its fetch.
    pub fn fetch(
        model: &Published,
        force: bool,
        progress: &mut dyn FnMut(Transfer),
    ) -> Result<Fetched> {
        if !force {
            if let Some(done) = model.cached() {
                return Ok(done);
            }
        }
        let downloads = super::home().join("downloads");
        // The cache's folders this fetch makes, innermost first: a fetch that fails leaves none.
        let made: Vec<PathBuf> = downloads
            .ancestors()
            .take_while(|d| !d.as_os_str().is_empty() && !d.exists())
            .map(Path::to_path_buf)
            .collect();
        std::fs::create_dir_all(&downloads).map_err(|e| Error::io(&downloads, e))?;
        let part_path = downloads.join(format!("{}.part", model.archive));
        let mut part = locked(&part_path)?;
        let remove_if_empty = |part: &File| {
            if part.metadata().map(|m| m.len()).unwrap_or(0) == 0 {
                let _ = std::fs::remove_file(&part_path);
                for dir in &made {
                    // Only an empty folder goes: another fetch may be using it.
                    let _ = std::fs::remove_dir(dir);
                }
            }
        };
        // Another process may have fetched it while this one waited for the lock.
        if !force {
            if let Some(done) = model.cached() {
                remove_if_empty(&part);
                return Ok(done);
            }
        }
        let bytes = match download(model, &mut part, &part_path, progress) {
            Ok(bytes) => bytes,
            Err(e) => {
                // A body cut short is kept for the next fetch to resume; nothing else is.
                remove_if_empty(&part);
                return Err(e);
            }
        };
        progress(Transfer::Checking);
        let result = install(model, &mut part, bytes);
        // Installed, or not a model: either way there is nothing to resume.
        let _ = std::fs::remove_file(&part_path);
        result
    }

    /// The partial file, open and exclusively locked: a lock taken on a file that another
    /// process removed meanwhile is taken again on the file now at the path.
    fn locked(path: &Path) -> Result<File> {
        loop {
            let file = OpenOptions::new()
                .create(true)
                .truncate(false)
                .read(true)
                .write(true)
                .open(path)
                .map_err(|e| Error::io(path, e))?;
            file.lock().map_err(|e| Error::io(path, e))?;
            if same_file(&file, path) {
                return Ok(file);
            }
        }
    }

    #[cfg(unix)]
    fn same_file(file: &File, path: &Path) -> bool {
        use std::os::unix::fs::MetadataExt;
        match (file.metadata(), std::fs::metadata(path)) {
            (Ok(a), Ok(b)) => a.ino() == b.ino() && a.dev() == b.dev(),
            _ => false,
        }
    }

    #[cfg(not(unix))]
    fn same_file(_: &File, path: &Path) -> bool {
        path.is_file()
    }

    /// Downloads the archive into `part`, resuming what it holds; returns the archive's size.
    fn download(
        model: &Published,
        part: &mut File,
        part_path: &Path,
        progress: &mut dyn FnMut(Transfer),
    ) -> Result<u64> {
        let url = model.url();
        let agent = agent();
        let mut last_problem = String::new();
        for _ in 0..ATTEMPTS {
            let have = part.metadata().map_err(|e| Error::io(part_path, e))?.len();
            let mut request = agent.get(&url);
            if have > 0 {
                request = request.header("Range", format!("bytes={have}-"));
            }
            let response = request.call().map_err(|e| model.failed(e.to_string()))?;
            let status = response.status().as_u16();
            let header = |name: &str| {
                response
                    .headers()
                    .get(name)
                    .and_then(|v| v.to_str().ok())
                    .map(str::to_string)
            };
            let length: Option<u64> = header("content-length").and_then(|v| v.parse().ok());
            let (start, total) = match status {
                206 => {
                    let total = header("content-range")
                        .and_then(|r| r.rsplit('/').next().and_then(|t| t.parse().ok()));
                    (have, total.or(length.map(|l| l + have)))
                }
                // The whole archive: a server that ignores ranges starts again.
                200 => (0, length),
                // The partial file is the whole archive already.
                416 if have > 0 => return Ok(have),
                _ => {
                    return Err(model.failed(format!(
                        "the server answered HTTP {status}{}",
                        if status == 404 { " (not found)" } else { "" }
                    )))
                }
            };
            part.set_len(start).map_err(|e| Error::io(part_path, e))?;
            part.seek(std::io::SeekFrom::Start(start))
                .map_err(|e| Error::io(part_path, e))?;
            let mut body = response.into_body().into_reader();
            let (outcome, bytes) = append(&mut body, part, part_path, start, &mut |bytes| {
                progress(Transfer::Downloaded { bytes, total })
            })?;
            match (outcome, total) {
                (Ok(()), Some(total)) if bytes == total => return Ok(bytes),
                (Ok(()), None) => return Ok(bytes),
                (Ok(()), Some(total)) => {
                    last_problem = format!("the body stopped at {bytes} of {total} bytes")
                }
                (Err(e), _) => last_problem = format!("the body stopped at {bytes} bytes: {e}"),
            }
        }
        Err(model.failed(format!(
            "{last_problem} ({ATTEMPTS} attempts; the partial file is kept and resumed by the \
             next fetch)"
        )))
    }

    /// The HTTPS client: rustls with ring's cryptography, timeouts, statuses as answers.
    fn agent() -> ureq::Agent {
        // ring's provider is deprecated for want of post-quantum key exchange; the weights are
        // public files, and aws-lc, which has it, builds a C library for minutes.
        #[allow(deprecated)]
        let provider = rustls::crypto::ring::default_provider();
        let tls = ureq::tls::TlsConfig::builder()
            .provider(ureq::tls::TlsProvider::Rustls)
            .unversioned_rustls_crypto_provider(std::sync::Arc::new(provider))
            .build();
        ureq::Agent::config_builder()
            .tls_config(tls)
            .timeout_connect(Some(Duration::from_secs(15)))
            .timeout_recv_response(Some(Duration::from_secs(60)))
            .timeout_recv_body(Some(Duration::from_secs(60)))
            .http_status_as_error(false)
            .build()
            .into()
    }

    /// Appends `body` to `part` from byte `start`, reporting the bytes held after each piece;
    /// returns whether the body ended cleanly (or how it broke off) and the bytes held. A write
    /// that fails is an error.
    fn append(
        body: &mut dyn Read,
        part: &mut File,
        part_path: &Path,
        start: u64,
        progress: &mut dyn FnMut(u64),
    ) -> Result<(std::result::Result<(), String>, u64)> {
        let mut bytes = start;
        let mut buffer = vec![0u8; 1 << 16];
        let outcome = loop {
            match body.read(&mut buffer) {
                Ok(0) => break Ok(()),
                Ok(n) => {
                    part.write_all(&buffer[..n])
                        .map_err(|e| Error::io(part_path, e))?;
                    bytes += n as u64;
                    progress(bytes);
                }
                Err(e) => break Err(e.to_string()),
            }
        };
        part.flush().map_err(|e| Error::io(part_path, e))?;
        Ok((outcome, bytes))
    }

    /// Checks the archive (its SHA-256, the networks in it, every tensor of them loaded) and
    /// moves the networks into the model's folder.
    fn install(model: &Published, part: &mut File, bytes: u64) -> Result<Fetched> {
        part.rewind().map_err(|e| Error::io(model.folder(), e))?;
        let mut hasher = Sha256::new();
        let mut buffer = vec![0u8; 1 << 16];
        loop {
            match part.read(&mut buffer) {
                Ok(0) => break,
                Ok(n) => hasher.update(&buffer[..n]),
                Err(e) => return Err(Error::io(model.folder(), e)),
            }
        }
        let sha256: String = hasher
            .finalize()
            .iter()
            .map(|b| format!("{b:02x}"))
            .collect();
        part.rewind().map_err(|e| Error::io(model.folder(), e))?;
        let folder = model.folder();
        let models = folder.parent().unwrap_or(&folder).to_path_buf();
        std::fs::create_dir_all(&models).map_err(|e| Error::io(&models, e))?;
        let tmp = models.join(format!(".{}.tmp-{}", model.name, std::process::id()));
        let result = unpack(model, part, &tmp).and_then(|()| {
            let record = Fetched {
                name: model.name.to_string(),
                url: model.url(),
                sha256,
                bytes,
            };
            let json = serde_json::to_string_pretty(&record).expect("a record serialises");
            std::fs::write(tmp.join(RECORD_FILE), json).map_err(|e| Error::io(&tmp, e))?;
            if folder.exists() {
                std::fs::remove_dir_all(&folder).map_err(|e| Error::io(&folder, e))?;
            }
            std::fs::rename(&tmp, &folder).map_err(|e| Error::io(&folder, e))?;
            Ok(record)
        });
        if result.is_err() {
            let _ = std::fs::remove_dir_all(&tmp);
        }
        result
    }

    /// The archive's networks (at its top level or in one folder) unpacked into `dir`, and
    /// loaded there to prove every tensor readable.
    fn unpack(model: &Published, archive: &mut File, dir: &PathBuf) -> Result<()> {
        let mut zip = zip::ZipArchive::new(archive)
            .map_err(|e| model.failed(format!("the archive is not a readable zip: {e}")))?;
        let names: Vec<String> = zip
            .file_names()
            .filter_map(|n| n.ok().map(|n| n.into_owned()))
            .collect();
        let entry_of = |stem: &str| {
            let file = format!("{stem}.pth");
            names.iter().find(|n| {
                let parts: Vec<&str> = n.trim_start_matches("./").split('/').collect();
                parts.len() <= 2 && parts.last() == Some(&file.as_str())
            })
        };
        let missing: Vec<&str> = model
            .networks()
            .into_iter()
            .filter(|stem| entry_of(stem).is_none())
            .collect();
        if !missing.is_empty() {
            return Err(model.failed(format!(
                "the archive holds no {} (not the ManyDepth model {})",
                missing
                    .iter()
                    .map(|s| format!("{s}.pth"))
                    .collect::<Vec<_>>()
                    .join(", "),
                model.name
            )));
        }
        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
        for stem in model.networks() {
            let name = entry_of(stem).expect("checked above").clone();
            let mut entry = zip
                .by_name(&name)
                .map_err(|e| model.failed(format!("{name}: {e}")))?;
            let path = dir.join(format!("{stem}.pth"));
            let mut out = File::create(&path).map_err(|e| Error::io(&path, e))?;
            std::io::copy(&mut entry, &mut out)
                .map_err(|e| model.failed(format!("{name} cannot be unpacked: {e}")))?;
        }
        let teacher = if model.teacher {
            Need::Required
        } else {
            Need::Skip
        };
        let options = LoadOptions {
            teacher,
            ..LoadOptions::default()
        };
        let device = crate::DeviceSpec::Cpu.open()?;
        load_model(dir, options, &device)
            .map_err(|e| model.failed(format!("the archive's networks do not load: {e}")))?;
        Ok(())
    }
}
