//! The authors' models by name, fetched from an HTTP server on the loopback address that each
//! test starts (`MANYDEPTH_WEIGHTS_URL`), into a cache folder of its own (`MANYDEPTH_HOME`):
//! success, an unreachable server, 404, a body cut short and resumed, an archive without the
//! networks, two fetches at once, a corrupt cached model. Nothing reaches beyond loopback.

use std::io::{BufRead, BufReader, Write};
use std::net::{TcpListener, TcpStream};
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::{Arc, Mutex, OnceLock};
use std::time::{Duration, Instant};

use manydepth_testkit::*;

/// How the test server answers.
#[derive(Clone, Copy, PartialEq)]
enum Serve {
    /// The archive, whole, to every request (ranges honoured).
    Whole,
    /// 404 to everything.
    NotFound,
    /// The first response stops half way through the body; ranges are honoured afterwards.
    CutOnce,
    /// The archive slowly (for two fetches to overlap).
    Slowly,
}

/// A server on 127.0.0.1 that serves `body` as `/KITTI_MR.zip` and records each request's
/// `Range` header (`-` where none).
struct Server {
    base: String,
    requests: Arc<Mutex<Vec<String>>>,
}

impl Server {
    fn start(body: Arc<Vec<u8>>, serve: Serve) -> Server {
        let listener = TcpListener::bind("127.0.0.1:0").unwrap();
        let base = format!("http://{}", listener.local_addr().unwrap());
        let requests = Arc::new(Mutex::new(vec![]));
        let seen = requests.clone();
        std::thread::spawn(move || {
            for stream in listener.incoming().flatten() {
                let (body, seen) = (body.clone(), seen.clone());
                std::thread::spawn(move || answer(stream, &body, serve, &seen));
            }
        });
        Server { base, requests }
    }

    fn requests(&self) -> Vec<String> {
        self.requests.lock().unwrap().clone()
    }
}

fn answer(mut stream: TcpStream, body: &[u8], serve: Serve, seen: &Mutex<Vec<String>>) {
    let mut reader = BufReader::new(stream.try_clone().unwrap());
    let mut request_line = String::new();
    let _ = reader.read_line(&mut request_line);
    let mut range = None;
    loop {
        let mut line = String::new();
        if reader.read_line(&mut line).unwrap_or(0) == 0 || line == "\r\n" {
            break;
        }
        if let Some(v) = line.to_ascii_lowercase().strip_prefix("range: bytes=") {
            range = v.trim().trim_end_matches('-').parse::<usize>().ok();
        }
    }
    let first = {
        let mut seen = seen.lock().unwrap();
        seen.push(range.map_or("-".into(), |r| r.to_string()));
        seen.len() == 1
    };
    if serve == Serve::NotFound || !request_line.contains("/KITTI_MR.zip ") {
        let _ = stream
            .write_all(b"HTTP/1.1 404 Not Found\r\nContent-Length: 0\r\nConnection: close\r\n\r\n");
        return;
    }
    let start = range.unwrap_or(0).min(body.len());
    let head = match range {
        Some(_) => format!(
            "HTTP/1.1 206 Partial Content\r\nContent-Length: {}\r\nContent-Range: bytes {start}-{}/{}\r\nConnection: close\r\n\r\n",
            body.len() - start,
            body.len() - 1,
            body.len()
        ),
        None => format!(
            "HTTP/1.1 200 OK\r\nContent-Length: {}\r\nConnection: close\r\n\r\n",
            body.len()
        ),
    };
    let _ = stream.write_all(head.as_bytes());
    let rest = &body[start..];
    match serve {
        Serve::CutOnce if first => {
            let _ = stream.write_all(&rest[..rest.len() / 2]);
        }
        Serve::Slowly => {
            for chunk in rest.chunks(4 << 20) {
                if stream.write_all(chunk).is_err() {
                    return;
                }
                std::thread::sleep(Duration::from_millis(100));
            }
        }
        _ => {
            let _ = stream.write_all(rest);
        }
    }
}

/// A zip of the reference weights in one top folder, as the authors' archives hold them
/// (stored, not compressed: the test is about the transfer), made once.
fn reference_zip() -> Arc<Vec<u8>> {
    static ZIP: OnceLock<Arc<Vec<u8>>> = OnceLock::new();
    ZIP.get_or_init(|| {
        let weights = reference(&shared(), "weights");
        let mut files: Vec<PathBuf> = std::fs::read_dir(&weights)
            .unwrap()
            .map(|e| e.unwrap().path())
            .filter(|p| p.extension().is_some_and(|e| e == "pth"))
            .collect();
        files.sort();
        Arc::new(zip_of(&files, "KITTI_MR/"))
    })
    .clone()
}

fn zip_of(files: &[PathBuf], folder: &str) -> Vec<u8> {
    let mut bytes = std::io::Cursor::new(vec![]);
    let mut zip = zip::ZipWriter::new(&mut bytes);
    let stored = zip::write::SimpleFileOptions::default()
        .compression_method(zip::CompressionMethod::Stored)
        .large_file(true);
    for f in files {
        let name = format!("{folder}{}", f.file_name().unwrap().to_string_lossy());
        zip.start_file(name, stored).unwrap();
        zip.write_all(&std::fs::read(f).unwrap()).unwrap();
    }
    zip.finish().unwrap();
    bytes.into_inner()
}

/// `manydepth` with the cache in `home` and archives from `base`.
fn manydepth(home: &Path, base: &str, args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_manydepth"))
        .args(args)
        .env("MANYDEPTH_HOME", home)
        .env("MANYDEPTH_WEIGHTS_URL", base)
        .output()
        .expect("run manydepth")
}

/// Every file under `dir`.
fn files(dir: &Path) -> Vec<PathBuf> {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return vec![];
    };
    entries
        .flatten()
        .flat_map(|e| match e.path() {
            p if p.is_dir() => files(&p),
            p => vec![p],
        })
        .collect()
}

fn stderr(run: &Output) -> String {
    String::from_utf8_lossy(&run.stderr).into_owned()
}

/// `infer --model KITTI_MR_640_192` on the demo pair in `assets/`.
fn infer_by_name(home: &Path, base: &str, out: &Path) -> Output {
    let a = assets();
    let (target, source) = (
        a.join("test_sequence_target.jpg"),
        a.join("test_sequence_source.jpg"),
    );
    infer_frames_by_name(home, base, out, &target, &source)
}

fn infer_frames_by_name(
    home: &Path,
    base: &str,
    out: &Path,
    target: &Path,
    source: &Path,
) -> Output {
    let s = |p: &Path| p.to_string_lossy().into_owned();
    manydepth(
        home,
        base,
        &[
            "infer",
            "--model",
            "KITTI_MR_640_192",
            "--target",
            &s(target),
            "--source",
            &s(source),
            "--intrinsics",
            &s(&assets().join("test_sequence_intrinsics.json")),
            "--out",
            &s(out),
        ],
    )
}

#[test]
fn the_list_names_the_three_models() {
    let home = tempfile::tempdir().unwrap();
    let run = manydepth(home.path(), "http://127.0.0.1:9", &["weights", "list"]);
    assert_success(&run);
    let out = String::from_utf8_lossy(&run.stdout);
    for name in [
        "KITTI_MR_640_192",
        "KITTI_HR_1024_320",
        "CityScapes_512_192",
    ] {
        assert!(out.contains(name), "{name}: {out}");
    }
    assert!(out.contains("not fetched"), "{out}");
    let unknown = manydepth(
        home.path(),
        "http://127.0.0.1:9",
        &["weights", "path", "KITTI"],
    );
    assert_refused(
        &unknown,
        "KITTI_MR_640_192, KITTI_HR_1024_320, CityScapes_512_192",
    );
}

#[test]
fn an_unreachable_server_fails_fast_naming_the_address_and_leaves_nothing() {
    // A port that was just free: nothing listens there.
    let port = TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let base = format!("http://127.0.0.1:{port}");
    let home = tempfile::tempdir().unwrap();
    let out = tempfile::tempdir().unwrap();
    let start = Instant::now();
    let run = infer_by_name(home.path(), &base, out.path());
    assert!(
        start.elapsed() < Duration::from_secs(20),
        "{:?}",
        start.elapsed()
    );
    assert_refused(&run, &format!("{base}/KITTI_MR.zip"));
    let message = stderr(&run);
    assert!(
        message.contains("unzip"),
        "says how to do it by hand: {message}"
    );
    assert!(files(out.path()).is_empty(), "nothing written");
    assert!(
        files(home.path()).is_empty(),
        "no file in the cache: {:?}",
        files(home.path())
    );
    assert_eq!(
        std::fs::read_dir(home.path()).unwrap().count(),
        0,
        "no folder either"
    );
}

#[test]
fn a_missing_archive_is_refused_naming_the_status() {
    let server = Server::start(Arc::new(vec![]), Serve::NotFound);
    let home = tempfile::tempdir().unwrap();
    let run = manydepth(
        home.path(),
        &server.base,
        &["weights", "fetch", "KITTI_MR_640_192"],
    );
    assert_refused(&run, "HTTP 404");
    assert!(files(home.path()).is_empty());
}

#[test]
fn an_archive_without_the_networks_is_refused_and_not_kept() {
    let dir = tempfile::tempdir().unwrap();
    let readme = dir.path().join("README.txt");
    std::fs::write(&readme, "not a model").unwrap();
    let server = Server::start(Arc::new(zip_of(&[readme], "")), Serve::Whole);
    let home = tempfile::tempdir().unwrap();
    let run = manydepth(
        home.path(),
        &server.base,
        &["weights", "fetch", "KITTI_MR_640_192"],
    );
    assert_refused(&run, "encoder.pth");
    assert!(files(home.path()).is_empty(), "{:?}", files(home.path()));
}

#[test]
#[cfg_attr(
    without_shared_data,
    ignore = "needs the reference data: ../shared or MANYDEPTH_SHARED"
)]
fn a_mirror_serves_the_model_by_name_and_it_gives_the_reference_disparity() {
    let shared = shared();
    let server = Server::start(reference_zip(), Serve::Whole);
    let home = tempfile::tempdir().unwrap();
    let out = tempfile::tempdir().unwrap();
    let frames = tempfile::tempdir().unwrap();
    let d = reference_frames(&shared, frames.path());
    let run = infer_frames_by_name(home.path(), &server.base, out.path(), &d.target, &d.source);
    assert_success(&run);
    assert!(stderr(&run).contains("sha256"), "{}", stderr(&run));
    let diff = npy_max_abs_diff(
        &out.path().join("test_sequence_target_disp_multi.npy"),
        &reference(&shared, "infer/multi/disp0.npy"),
    );
    assert!(diff < 1e-4, "max abs diff {diff}");
    // Fetched once: the second run finds it in the cache.
    let again = infer_by_name(home.path(), &server.base, out.path());
    assert_success(&again);
    assert_eq!(server.requests().len(), 1, "{:?}", server.requests());
    let path = manydepth(
        home.path(),
        &server.base,
        &["weights", "path", "KITTI_MR_640_192"],
    );
    let folder = PathBuf::from(String::from_utf8_lossy(&path.stdout).trim());
    assert!(folder.join("encoder.pth").is_file() && folder.join("fetched.json").is_file());
    // A corrupt copy is refused with the way out, and fetched again with --force.
    std::fs::write(folder.join("encoder.pth"), b"truncated").unwrap();
    let broken = infer_by_name(home.path(), &server.base, out.path());
    assert_refused(&broken, "--force");
    let fixed = manydepth(
        home.path(),
        &server.base,
        &["weights", "fetch", "KITTI_MR_640_192", "--force"],
    );
    assert_success(&fixed);
    assert_success(&infer_by_name(home.path(), &server.base, out.path()));
}

#[test]
#[cfg_attr(
    without_shared_data,
    ignore = "needs the reference data: ../shared or MANYDEPTH_SHARED"
)]
fn a_body_cut_short_is_resumed_with_a_range_request() {
    let body = reference_zip();
    let server = Server::start(body.clone(), Serve::CutOnce);
    let home = tempfile::tempdir().unwrap();
    let run = manydepth(
        home.path(),
        &server.base,
        &["weights", "fetch", "KITTI_MR_640_192"],
    );
    assert_success(&run);
    let requests = server.requests();
    assert_eq!(requests[0], "-", "{requests:?}");
    assert_eq!(requests[1], (body.len() / 2).to_string(), "{requests:?}");
    let downloads = home.path().join("downloads");
    assert!(files(&downloads).is_empty(), "the partial file is gone");
}

#[test]
#[cfg_attr(
    without_shared_data,
    ignore = "needs the reference data: ../shared or MANYDEPTH_SHARED"
)]
fn two_fetches_at_once_download_once() {
    let server = Server::start(reference_zip(), Serve::Slowly);
    let home = tempfile::tempdir().unwrap();
    let fetch = || {
        Command::new(env!("CARGO_BIN_EXE_manydepth"))
            .args(["weights", "fetch", "KITTI_MR_640_192"])
            .env("MANYDEPTH_HOME", home.path())
            .env("MANYDEPTH_WEIGHTS_URL", &server.base)
            .spawn()
            .unwrap()
    };
    let (a, b) = (fetch(), fetch());
    for child in [a, b] {
        let out = child.wait_with_output().unwrap();
        assert!(out.status.success());
    }
    assert_eq!(server.requests(), ["-"], "one download");
}
