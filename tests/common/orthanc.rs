//! A real PACS for the DICOMweb tests: Orthanc (Debian's `orthanc`) with its DICOMweb
//! plugin (`orthanc-dicomweb`), one per test, on a free 127.0.0.1 port with a
//! configuration of its own (storage in a temporary directory, no DICOM listener, no
//! authentication), killed when dropped. Without Orthanc a test says it is skipped and
//! passes, except under `CI=true`, where it fails: CI must not go green on tests it never
//! ran. `ABLATION_ORTHANC` and `ABLATION_ORTHANC_DICOMWEB` name the binary and the plugin
//! where they are not where Debian puts them. Included with
//! `#[path = "common/orthanc.rs"] mod orthanc;`.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use serde_json::json;

/// Whether `CI=true` is set: then a test without Orthanc fails.
pub fn in_ci() -> bool {
    std::env::var("CI").is_ok_and(|v| v.eq_ignore_ascii_case("true") || v == "1")
}

/// Says that `test` is skipped because `why` (written past the harness's capture, so a run
/// shows what it skipped); under `CI=true` fails it instead.
fn skip(test: &str, why: &str) {
    assert!(
        !in_ci(),
        "{test}: CI=true but {why} (apt-get install orthanc orthanc-dicomweb)"
    );
    use std::io::Write;
    let _ = writeln!(std::io::stderr(), "skipped {test}: {why}");
}

fn on_path(name: &str) -> Option<PathBuf> {
    let path = std::env::var_os("PATH")?;
    std::env::split_paths(&path)
        .map(|d| d.join(name))
        .find(|p| p.is_file())
}

/// The Orthanc binary: `ABLATION_ORTHANC`, else `Orthanc` on the PATH, else Debian's
/// `/usr/sbin/Orthanc` (sbin is not on every user's PATH).
fn binary() -> Option<PathBuf> {
    if let Some(p) = std::env::var_os("ABLATION_ORTHANC") {
        return Some(PathBuf::from(p));
    }
    on_path("Orthanc").or_else(|| {
        let p = PathBuf::from("/usr/sbin/Orthanc");
        p.is_file().then_some(p)
    })
}

/// The DICOMweb plugin: `ABLATION_ORTHANC_DICOMWEB`, else the shared object the Debian
/// package installs (`dpkg -L orthanc-dicomweb`), else its usual place.
fn plugin() -> Option<PathBuf> {
    if let Some(p) = std::env::var_os("ABLATION_ORTHANC_DICOMWEB") {
        return Some(PathBuf::from(p));
    }
    let listed = Command::new("dpkg")
        .args(["-L", "orthanc-dicomweb"])
        .output()
        .ok()
        .filter(|o| o.status.success())
        .map(|o| String::from_utf8_lossy(&o.stdout).into_owned())
        .unwrap_or_default();
    listed
        .lines()
        .map(PathBuf::from)
        .find(|p| {
            p.file_name()
                .is_some_and(|n| n.to_string_lossy().starts_with("libOrthancDicomWeb.so"))
                && p.is_file()
        })
        .or_else(|| {
            let p = PathBuf::from("/usr/share/orthanc/plugins/libOrthancDicomWeb.so");
            p.is_file().then_some(p)
        })
}

/// A running Orthanc.
pub struct Orthanc {
    child: Option<Child>,
    pub port: u16,
    dir: tempfile::TempDir,
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

impl Orthanc {
    /// Orthanc for `test`, answering DICOMweb; None (the test skipped) where it is not
    /// installed.
    pub async fn start(test: &str) -> Option<Orthanc> {
        let Some(bin) = binary() else {
            skip(test, "Orthanc is not installed");
            return None;
        };
        let Some(plugin) = plugin() else {
            skip(test, "Orthanc's DICOMweb plugin is not installed");
            return None;
        };
        // A port taken between the probe and Orthanc's bind makes it exit: try another.
        let mut last = String::new();
        for _ in 0..3 {
            match Orthanc::try_start(&bin, &plugin).await {
                Ok(o) => return Some(o),
                Err(log) => last = log,
            }
        }
        panic!("{test}: Orthanc did not start:\n{last}");
    }

    async fn try_start(bin: &Path, plugin: &Path) -> Result<Orthanc, String> {
        let dir = tempfile::tempdir().unwrap();
        let port = free_port();
        let storage = dir.path().join("storage");
        let config = json!({
            "Name": "ablation-test",
            "StorageDirectory": storage,
            "IndexDirectory": storage,
            "HttpPort": port,
            "HttpServerEnabled": true,
            "DicomServerEnabled": false,
            "RemoteAccessAllowed": true,
            "AuthenticationEnabled": false,
            "SaveJobs": false,
            "HttpThreadsCount": 4,
            "Plugins": [plugin],
            "DicomWeb": {"Enable": true, "Root": "/dicom-web/"}
        });
        let cfg = dir.path().join("orthanc.json");
        std::fs::write(&cfg, serde_json::to_vec_pretty(&config).unwrap()).unwrap();
        let log = dir.path().join("orthanc.log");
        let child = Command::new(bin)
            .arg(&cfg)
            .current_dir(dir.path())
            .stdin(Stdio::null())
            .stdout(std::fs::File::create(&log).unwrap())
            .stderr(std::fs::File::create(dir.path().join("orthanc.err")).unwrap())
            .spawn()
            .map_err(|e| format!("cannot run {}: {e}", bin.display()))?;
        let mut o = Orthanc {
            child: Some(child),
            port,
            dir,
        };
        let client = reqwest::Client::new();
        let t0 = Instant::now();
        while t0.elapsed() < Duration::from_secs(60) {
            if let Some(Ok(Some(_))) = o.child.as_mut().map(Child::try_wait) {
                return Err(o.log());
            }
            if let Ok(r) = client.get(o.url("/dicom-web/studies")).send().await {
                if r.status().is_success() {
                    return Ok(o);
                }
            }
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
        Err(format!("no DICOMweb answer within 60 s\n{}", o.log()))
    }

    /// What Orthanc wrote (it logs to stderr).
    pub fn log(&self) -> String {
        let read = |n: &str| std::fs::read_to_string(self.dir.path().join(n)).unwrap_or_default();
        read("orthanc.log") + &read("orthanc.err")
    }

    pub fn url(&self, path: &str) -> String {
        format!("http://127.0.0.1:{}{path}", self.port)
    }

    /// The DICOMweb root, as `--dicomweb-url` takes it.
    pub fn dicomweb_url(&self) -> String {
        self.url("/dicom-web")
    }

    /// SIGKILL and reap: the port then refuses connections.
    pub fn stop(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

impl Drop for Orthanc {
    fn drop(&mut self) {
        self.stop();
    }
}
