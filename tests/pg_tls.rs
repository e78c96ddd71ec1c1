//! TLS to PostgreSQL, against a server this test starts itself: `initdb` on a free port in
//! a temporary directory, a certificate authority and a server certificate for `localhost`
//! made with the openssl command, and `pg_hba.conf` accepting TLS connections only (so a
//! store that connects at all connects encrypted).
//!
//! Needs the PostgreSQL 15 binaries (`/usr/lib/postgresql/15/bin`), `openssl`, and root
//! (the server runs as the `postgres` user). Without them the test says it is skipped,
//! except under `CI=true`, where it fails.

use std::net::TcpListener;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use ablation_planner::service::store::{JobReads, PostgresStore, Store, StoreError};

const BIN: &str = "/usr/lib/postgresql/15/bin";

fn run(cmd: &mut Command) {
    let out = cmd.output().unwrap_or_else(|e| panic!("{cmd:?}: {e}"));
    assert!(
        out.status.success(),
        "{cmd:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// Whether this machine can run the server; says why not (and fails under `CI=true`).
fn can_run() -> bool {
    let missing = [
        (
            Path::new(BIN).join("initdb").exists(),
            "the PostgreSQL 15 binaries",
        ),
        (
            Command::new("openssl").arg("version").output().is_ok(),
            "openssl",
        ),
        (
            Command::new("id")
                .arg("postgres")
                .output()
                .is_ok_and(|o| o.status.success()),
            "a postgres user",
        ),
        (
            Command::new("runuser").arg("--help").output().is_ok(),
            "runuser",
        ),
    ];
    let why: Vec<&str> = missing
        .iter()
        .filter(|(ok, _)| !ok)
        .map(|(_, w)| *w)
        .collect();
    let ci = std::env::var("CI").is_ok_and(|v| v.eq_ignore_ascii_case("true"));
    assert!(why.is_empty() || !ci, "CI=true and no {}", why.join(", "));
    if !why.is_empty() {
        eprintln!("skipped pg_tls: no {}", why.join(", "));
    }
    why.is_empty()
}

/// A certificate authority and, signed by it, a certificate for `localhost` only.
fn certificates(dir: &Path) {
    let ossl = |args: &[&str]| run(Command::new("openssl").args(args).current_dir(dir));
    for ca in ["ca", "other-ca"] {
        ossl(&[
            "req",
            "-x509",
            "-newkey",
            "rsa:2048",
            "-nodes",
            "-days",
            "2",
            "-subj",
            &format!("/CN={ca}"),
            "-addext",
            "basicConstraints=critical,CA:TRUE",
            "-addext",
            "keyUsage=critical,keyCertSign,cRLSign",
            "-keyout",
            &format!("{ca}.key"),
            "-out",
            &format!("{ca}.crt"),
        ]);
    }
    ossl(&[
        "req",
        "-newkey",
        "rsa:2048",
        "-nodes",
        "-subj",
        "/CN=localhost",
        "-keyout",
        "server.key",
        "-out",
        "server.csr",
    ]);
    std::fs::write(
        dir.join("server.ext"),
        "subjectAltName=DNS:localhost\nbasicConstraints=CA:FALSE\n\
         keyUsage=digitalSignature,keyEncipherment\nextendedKeyUsage=serverAuth\n",
    )
    .unwrap();
    ossl(&[
        "x509",
        "-req",
        "-in",
        "server.csr",
        "-CA",
        "ca.crt",
        "-CAkey",
        "ca.key",
        "-CAcreateserial",
        "-days",
        "2",
        "-extfile",
        "server.ext",
        "-out",
        "server.crt",
    ]);
}

/// The server, stopped (and its directory removed) on drop.
struct Server {
    child: Child,
    port: u16,
    dir: tempfile::TempDir,
}

impl Server {
    fn start() -> Server {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path().to_path_buf();
        certificates(&d);
        let data = d.join("data");
        run(Command::new("chown")
            .args(["-R", "postgres:postgres"])
            .arg(&d));
        run(Command::new("chmod").args(["0700"]).arg(&d));
        run(Command::new("chmod")
            .args(["0600"])
            .arg(d.join("server.key")));
        run(Command::new("runuser")
            .args(["-u", "postgres", "--"])
            .arg(Path::new(BIN).join("initdb"))
            .args(["-A", "trust", "-U", "postgres", "-D"])
            .arg(&data)
            .stdout(Stdio::null()));
        std::fs::write(
            data.join("pg_hba.conf"),
            "local all all trust\nhostssl all all 127.0.0.1/32 trust\n",
        )
        .unwrap();
        let port = TcpListener::bind("127.0.0.1:0")
            .unwrap()
            .local_addr()
            .unwrap()
            .port();
        let file = |f: &str| format!("{}", d.join(f).display());
        let child = Command::new("runuser")
            .args(["-u", "postgres", "--"])
            .arg(Path::new(BIN).join("postgres"))
            .arg("-D")
            .arg(&data)
            .args(["-p", &port.to_string(), "-k", &file(""), "-c"])
            .arg("listen_addresses=127.0.0.1")
            .args(["-c", "ssl=on", "-c"])
            .arg(format!("ssl_cert_file={}", file("server.crt")))
            .arg("-c")
            .arg(format!("ssl_key_file={}", file("server.key")))
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        let s = Server { child, port, dir };
        let t0 = Instant::now();
        while std::net::TcpStream::connect(("127.0.0.1", port)).is_err() {
            assert!(
                t0.elapsed() < Duration::from_secs(60),
                "the server did not start"
            );
            std::thread::sleep(Duration::from_millis(100));
        }
        s
    }

    fn url(&self, host: &str, query: &str) -> String {
        format!("postgres://postgres@{host}:{}/postgres?{query}", self.port)
    }

    fn path(&self, f: &str) -> PathBuf {
        self.dir.path().join(f)
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        // SIGTERM to runuser reaches the server: a smart shutdown.
        unsafe { libc::kill(self.child.id() as i32, libc::SIGTERM) };
        let _ = self.child.wait();
    }
}

fn connect(url: &str) -> Result<PostgresStore, StoreError> {
    PostgresStore::connect(url, 2)
}

#[test]
fn tls_modes_against_a_server_with_its_own_authority() {
    if !can_run() {
        return;
    }
    let server = Server::start();
    let ca = server.path("ca.crt").display().to_string();
    let other = server.path("other-ca.crt").display().to_string();

    // The server takes TLS only: plaintext is refused.
    let err = connect(&server.url("127.0.0.1", "sslmode=disable"))
        .err()
        .expect("plaintext refused");
    assert!(matches!(err, StoreError::Backend(_)), "{err}");

    // require: encrypted; the certificate is not checked.
    let s = connect(&server.url("127.0.0.1", "sslmode=require")).unwrap();
    s.ping().unwrap();
    assert_eq!(s.job_counts().unwrap().len(), 0);
    drop(s);

    // verify-full: the chain to our authority and the name `localhost`.
    let s = connect(&server.url(
        "localhost",
        &format!("sslmode=verify-full&sslrootcert={ca}"),
    ))
    .unwrap();
    s.ping().unwrap();
    drop(s);

    // verify-full against the wrong host name: refused.
    let err = connect(&server.url(
        "127.0.0.1",
        &format!("sslmode=verify-full&sslrootcert={ca}"),
    ))
    .err()
    .expect("the certificate does not name 127.0.0.1");
    assert!(
        err.to_string().to_lowercase().contains("certificate"),
        "{err}"
    );

    // verify-ca checks the chain, not the name.
    let s =
        connect(&server.url("127.0.0.1", &format!("sslmode=verify-ca&sslrootcert={ca}"))).unwrap();
    s.ping().unwrap();
    drop(s);

    // Another authority: refused, whatever the name.
    let err = connect(&server.url(
        "localhost",
        &format!("sslmode=verify-full&sslrootcert={other}"),
    ))
    .err()
    .expect("not our authority");
    assert!(
        err.to_string().to_lowercase().contains("certificate"),
        "{err}"
    );

    // require with a root file checks the chain (libpq's reading of it).
    assert!(
        connect(&server.url("localhost", &format!("sslmode=require&sslrootcert={other}"))).is_err()
    );

    // A verifying mode without a root is a configuration error, before any connection.
    let err = connect(&server.url("localhost", "sslmode=verify-full"))
        .err()
        .expect("refused");
    assert!(matches!(err, StoreError::Config(_)), "{err}");
}
