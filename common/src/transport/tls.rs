//! TLS material for gRPC (`grpcs://`): what a learner serves with and what an actor or
//! client trusts, read from PEM files and checked as they are read. The transports turn
//! it into rustls configurations (`grpc`); this module holds bytes only, so it builds
//! without the gRPC feature.
//!
//! Who may send the bearer token where: [`token_allowed`] (over TLS, or to loopback).

use std::fmt;
use std::path::{Path, PathBuf};

/// A PEM file that could not be used.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{}: {reason}", path.display())]
pub struct TlsFileError {
    /// The file.
    pub path: PathBuf,
    /// What is wrong with it.
    pub reason: String,
}

/// Reads a PEM file holding at least one block labelled as `what` asks
/// (`CERTIFICATE`, or any `PRIVATE KEY`).
fn read_pem(path: &Path, what: Pem) -> Result<Vec<u8>, TlsFileError> {
    let bad = |reason: String| TlsFileError {
        path: path.to_owned(),
        reason,
    };
    let bytes = std::fs::read(path).map_err(|e| bad(format!("cannot read: {e}")))?;
    let text = std::str::from_utf8(&bytes).map_err(|_| bad("not a PEM file (not text)".into()))?;
    let labels: Vec<&str> = text
        .lines()
        .filter_map(|l| l.trim().strip_prefix("-----BEGIN ")?.strip_suffix("-----"))
        .collect();
    if labels.is_empty() {
        return Err(bad("not a PEM file (no -----BEGIN ...----- block)".into()));
    }
    let found = match what {
        Pem::Certificate => labels.contains(&"CERTIFICATE"),
        Pem::Key => labels.iter().any(|l| l.ends_with("PRIVATE KEY")),
    };
    if !found {
        return Err(bad(format!(
            "holds {} but no {} block",
            labels.join(", "),
            match what {
                Pem::Certificate => "CERTIFICATE",
                Pem::Key => "PRIVATE KEY",
            }
        )));
    }
    Ok(bytes)
}

#[derive(Debug, Clone, Copy)]
enum Pem {
    Certificate,
    Key,
}

/// A certificate chain and its private key, PEM.
#[derive(Clone, PartialEq, Eq)]
pub struct Identity {
    /// The certificate chain (leaf first).
    pub cert_pem: Vec<u8>,
    /// The private key.
    pub key_pem: Vec<u8>,
}

impl fmt::Debug for Identity {
    // Never print a private key.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Identity")
            .field("cert_pem", &format_args!("{} bytes", self.cert_pem.len()))
            .field("key_pem", &"<redacted>")
            .finish()
    }
}

impl Identity {
    /// Reads a certificate chain and its key.
    pub fn from_files(cert: &Path, key: &Path) -> Result<Self, TlsFileError> {
        Ok(Self {
            cert_pem: read_pem(cert, Pem::Certificate)?,
            key_pem: read_pem(key, Pem::Key)?,
        })
    }
}

/// What a learner's gRPC server serves TLS with.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ServerTls {
    /// The server's certificate and key.
    pub identity: Identity,
    /// With a CA: mutual TLS, every client must show a certificate it signed.
    pub client_ca_pem: Option<Vec<u8>>,
}

impl ServerTls {
    /// Reads `--tls-cert`, `--tls-key` and, for mutual TLS, `--tls-client-ca`.
    pub fn from_files(
        cert: &Path,
        key: &Path,
        client_ca: Option<&Path>,
    ) -> Result<Self, TlsFileError> {
        Ok(Self {
            identity: Identity::from_files(cert, key)?,
            client_ca_pem: client_ca
                .map(|p| read_pem(p, Pem::Certificate))
                .transpose()?,
        })
    }
}

/// What an actor or client trusts when it connects over `grpcs://`.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct ClientTls {
    /// The CA that signed the learner's certificate; none: the system's roots.
    pub ca_pem: Option<Vec<u8>>,
    /// The client's certificate, for a learner that asks for one (mutual TLS).
    pub identity: Option<Identity>,
}

impl ClientTls {
    /// Reads `--tls-ca` and, for mutual TLS, `--tls-cert` with `--tls-key`.
    pub fn from_files(
        ca: Option<&Path>,
        cert: Option<&Path>,
        key: Option<&Path>,
    ) -> Result<Self, TlsFileError> {
        let identity = match (cert, key) {
            (Some(c), Some(k)) => Some(Identity::from_files(c, k)?),
            (None, None) => None,
            (Some(c), None) | (None, Some(c)) => {
                return Err(TlsFileError {
                    path: c.to_owned(),
                    reason:
                        "a client certificate needs its key: give --tls-cert and --tls-key together"
                            .into(),
                });
            }
        };
        Ok(Self {
            ca_pem: ca.map(|p| read_pem(p, Pem::Certificate)).transpose()?,
            identity,
        })
    }
}

/// How an actor or client authenticates to a gRPC learner.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct ClientAuth {
    /// The bearer token the learner requires.
    pub token: Option<String>,
    /// TLS settings for `grpcs://` addresses.
    pub tls: ClientTls,
}

/// True when `host` (a name or an IP, IPv6 with or without brackets) is this host's
/// loopback: `localhost` or a loopback address.
pub fn is_loopback_host(host: &str) -> bool {
    let host = host.trim_start_matches('[').trim_end_matches(']');
    host.eq_ignore_ascii_case("localhost")
        || host
            .parse::<std::net::IpAddr>()
            .is_ok_and(|ip| ip.is_loopback())
}

/// The host part of `HOST:PORT` (brackets of an IPv6 literal removed).
pub fn host_of(host_port: &str) -> &str {
    let host = host_port.rsplit_once(':').map_or(host_port, |(h, _)| h);
    host.trim_start_matches('[').trim_end_matches(']')
}

/// Whether a bearer token may be sent to `host_port`: over TLS always, in clear text
/// only to loopback (elsewhere anyone on the path could read and reuse it).
pub fn token_allowed(host_port: &str, tls: bool) -> bool {
    tls || is_loopback_host(host_of(host_port))
}

/// Certificates made at run time for tests (feature `test-pki`): a CA, a server
/// certificate for `localhost` and 127.0.0.1 and a client certificate it signed.
#[cfg(any(test, feature = "test-pki"))]
pub mod test_pki {
    use super::Identity;
    use std::path::{Path, PathBuf};

    /// A test CA and two certificates it signed.
    #[derive(Debug, Clone)]
    pub struct TestPki {
        /// The CA's certificate (PEM).
        pub ca_pem: String,
        /// The server's certificate, for `localhost` and 127.0.0.1.
        pub server: Identity,
        /// A client's certificate (mutual TLS).
        pub client: Identity,
    }

    /// A fresh CA and its two certificates.
    pub fn pki() -> TestPki {
        pki_for(&["localhost", "127.0.0.1"])
    }

    /// A fresh CA and its two certificates, the server's for these names (DNS names
    /// or IP addresses, e.g. a container's).
    #[allow(clippy::expect_used)] // test support: rcgen failing is a broken test setup
    pub fn pki_for(server_names: &[&str]) -> TestPki {
        use rcgen::{BasicConstraints, CertificateParams, DnType, IsCa, Issuer, KeyPair};
        let ca_key = KeyPair::generate().expect("ca key");
        let mut ca_params = CertificateParams::new(Vec::new()).expect("ca params");
        ca_params.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
        ca_params
            .distinguished_name
            .push(DnType::CommonName, "delayrl test CA");
        let ca = ca_params.self_signed(&ca_key).expect("ca");
        let issuer = Issuer::new(ca_params, ca_key);
        let leaf = |names: Vec<String>| {
            let key = KeyPair::generate().expect("key");
            let cert = CertificateParams::new(names)
                .expect("params")
                .signed_by(&key, &issuer)
                .expect("signed");
            Identity {
                cert_pem: cert.pem().into_bytes(),
                key_pem: key.serialize_pem().into_bytes(),
            }
        };
        TestPki {
            ca_pem: ca.pem(),
            server: leaf(server_names.iter().map(|n| (*n).to_owned()).collect()),
            client: leaf(vec!["actor".into()]),
        }
    }

    /// The files of a [`TestPki`] written into a folder.
    #[derive(Debug, Clone)]
    pub struct PkiFiles {
        /// `ca.pem`.
        pub ca: PathBuf,
        /// `server.pem`, `server.key`.
        pub server: (PathBuf, PathBuf),
        /// `client.pem`, `client.key`.
        pub client: (PathBuf, PathBuf),
    }

    impl TestPki {
        /// Writes the CA and both certificates with their keys into `dir`.
        pub fn write(&self, dir: &Path) -> std::io::Result<PkiFiles> {
            std::fs::create_dir_all(dir)?;
            let put = |name: &str, bytes: &[u8]| -> std::io::Result<PathBuf> {
                let path = dir.join(name);
                std::fs::write(&path, bytes)?;
                Ok(path)
            };
            Ok(PkiFiles {
                ca: put("ca.pem", self.ca_pem.as_bytes())?,
                server: (
                    put("server.pem", &self.server.cert_pem)?,
                    put("server.key", &self.server.key_pem)?,
                ),
                client: (
                    put("client.pem", &self.client.cert_pem)?,
                    put("client.key", &self.client.key_pem)?,
                ),
            })
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scratch(name: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("delayrl-tls-{}-{name}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("scratch");
        dir
    }

    #[test]
    fn loopback_hosts_are_told_apart() {
        for h in [
            "localhost",
            "LOCALHOST",
            "127.0.0.1",
            "127.3.4.5",
            "::1",
            "[::1]",
        ] {
            assert!(is_loopback_host(h), "{h}");
        }
        for h in [
            "10.0.0.1",
            "learner",
            "0.0.0.0",
            "localhost.example",
            "[2001:db8::1]",
        ] {
            assert!(!is_loopback_host(h), "{h}");
        }
        assert_eq!(host_of("[::1]:50051"), "::1");
        assert_eq!(host_of("learner.lan:443"), "learner.lan");
        assert!(token_allowed("127.0.0.1:1", false));
        assert!(!token_allowed("10.1.2.3:50051", false));
        assert!(token_allowed("10.1.2.3:50051", true));
    }

    #[test]
    fn pem_files_are_checked_as_they_are_read() {
        let dir = scratch("pem");
        let cert = dir.join("cert.pem");
        let key = dir.join("key.pem");
        let junk = dir.join("junk.pem");
        std::fs::write(
            &cert,
            "-----BEGIN CERTIFICATE-----\nAAAA\n-----END CERTIFICATE-----\n",
        )
        .expect("write");
        std::fs::write(
            &key,
            "-----BEGIN PRIVATE KEY-----\nAAAA\n-----END PRIVATE KEY-----\n",
        )
        .expect("write");
        std::fs::write(&junk, "hello").expect("write");
        assert!(ServerTls::from_files(&cert, &key, Some(&cert)).is_ok());
        // A key where the certificate belongs, and the other way round.
        let e = ServerTls::from_files(&key, &key, None).expect_err("key as cert");
        assert!(e.to_string().contains("no CERTIFICATE block"), "{e}");
        let e = Identity::from_files(&cert, &cert).expect_err("cert as key");
        assert!(e.to_string().contains("no PRIVATE KEY block"), "{e}");
        let e = ClientTls::from_files(Some(&junk), None, None).expect_err("junk");
        assert!(
            e.to_string().contains("junk.pem") && e.to_string().contains("not a PEM"),
            "{e}"
        );
        let e = ClientTls::from_files(None, Some(&cert), None).expect_err("no key");
        assert!(e.to_string().contains("--tls-key"), "{e}");
        let e =
            ClientTls::from_files(Some(&dir.join("absent.pem")), None, None).expect_err("absent");
        assert!(e.to_string().contains("cannot read"), "{e}");
        let dbg = format!("{:?}", Identity::from_files(&cert, &key).expect("identity"));
        assert!(dbg.contains("redacted") && !dbg.contains("AAAA"), "{dbg}");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
