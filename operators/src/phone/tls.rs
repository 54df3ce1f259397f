//! `phone.web`'s HTTPS: browsers give sensors only to secure contexts, and a
//! phone on the Wi-Fi reaches the host by its address, not as localhost. So
//! flow makes a self-signed certificate on first use and keeps it, and the
//! phone accepts it once.

use std::io::Write;
use std::os::unix::fs::OpenOptionsExt;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use rustls::pki_types::pem::PemObject;
use rustls::pki_types::{CertificateDer, PrivateKeyDer};

/// Where certificates are kept unless the graph says: the user's data
/// directory (`$XDG_DATA_HOME`, else `~/.local/share`), `flow/phone.web`.
pub fn default_dir() -> PathBuf {
    let data = std::env::var_os("XDG_DATA_HOME")
        .filter(|d| !d.is_empty())
        .map(PathBuf::from)
        .or_else(|| std::env::var_os("HOME").map(|home| PathBuf::from(home).join(".local/share")))
        .unwrap_or_else(|| PathBuf::from("."));
    data.join("flow/phone.web")
}

/// A TLS configuration and where its certificate is kept.
pub struct Tls {
    /// The server's configuration.
    pub config: Arc<rustls::ServerConfig>,
    /// The certificate file.
    pub certificate: PathBuf,
    /// Whether it was made now (the phone must accept it again).
    pub created: bool,
}

const CERTIFICATE: &str = "cert.pem";
const KEY: &str = "key.pem";
/// The names the certificate was made for, one per line.
const NAMES: &str = "names.txt";

/// The certificate kept in `dir` if it covers `names` (host names and
/// addresses), else a new one for them, kept there.
pub fn load_or_create(dir: &Path, names: &[String]) -> Result<Tls, String> {
    let kept: Vec<String> = std::fs::read_to_string(dir.join(NAMES))
        .map(|text| text.lines().map(str::to_owned).collect())
        .unwrap_or_default();
    let covered = names.iter().all(|name| kept.contains(name));
    let created = !(covered && dir.join(CERTIFICATE).is_file() && dir.join(KEY).is_file());
    if created {
        create(dir, names).map_err(|e| format!("cannot keep a certificate in {}: {e}", dir.display()))?;
    }
    let read_error = |e: rustls::pki_types::pem::Error| {
        format!("cannot read the certificate kept in {}: {e} (delete the directory to make a new one)", dir.display())
    };
    let certificates: Vec<CertificateDer<'static>> = CertificateDer::pem_file_iter(dir.join(CERTIFICATE))
        .map_err(read_error)?
        .collect::<Result<_, _>>()
        .map_err(read_error)?;
    let key = PrivateKeyDer::from_pem_file(dir.join(KEY)).map_err(read_error)?;
    // ring builds with a C compiler alone (aws-lc-rs, rustls' preferred
    // provider, needs more); a phone on the local network needs no
    // post-quantum key exchange, the reason ring's provider is deprecated.
    #[allow(deprecated)]
    let provider = rustls::crypto::ring::default_provider();
    let config = rustls::ServerConfig::builder_with_provider(Arc::new(provider))
        .with_safe_default_protocol_versions()
        .and_then(|builder| builder.with_no_client_auth().with_single_cert(certificates, key))
        .map_err(|e| {
            format!("the certificate kept in {} is unusable: {e} (delete it to make a new one)", dir.display())
        })?;
    Ok(Tls { config: Arc::new(config), certificate: dir.join(CERTIFICATE), created })
}

/// Makes a self-signed certificate for `names` and keeps it in `dir` (the key readable by its owner only).
fn create(dir: &Path, names: &[String]) -> Result<(), Box<dyn std::error::Error>> {
    let mut params = rcgen::CertificateParams::new(names.to_vec())?;
    params.distinguished_name.push(rcgen::DnType::CommonName, "flow phone.web");
    let key = rcgen::KeyPair::generate()?;
    let certificate = params.self_signed(&key)?;
    std::fs::create_dir_all(dir)?;
    write_replacing(&dir.join(KEY), key.serialize_pem().as_bytes(), 0o600)?;
    write_replacing(&dir.join(CERTIFICATE), certificate.pem().as_bytes(), 0o644)?;
    write_replacing(&dir.join(NAMES), names.join("\n").as_bytes(), 0o644)?;
    Ok(())
}

/// Writes `bytes` to a temporary file beside `path` and renames it over `path`,
/// so a crash leaves the old file or the new one, never half of one.
fn write_replacing(path: &Path, bytes: &[u8], mode: u32) -> std::io::Result<()> {
    let temporary = path.with_extension("tmp");
    let mut file = std::fs::OpenOptions::new().write(true).create(true).truncate(true).mode(mode).open(&temporary)?;
    file.write_all(bytes)?;
    file.sync_all()?;
    std::fs::rename(&temporary, path)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_certificate_is_made_once_and_kept_until_a_name_is_new() {
        let dir = tempfile::tempdir().unwrap();
        let names = vec!["localhost".to_string(), "127.0.0.1".to_string()];
        assert!(load_or_create(dir.path(), &names).unwrap().created);
        let kept = std::fs::read(dir.path().join(CERTIFICATE)).unwrap();
        assert!(!load_or_create(dir.path(), &names[..1]).unwrap().created, "a subset of the names is covered");
        assert_eq!(std::fs::read(dir.path().join(CERTIFICATE)).unwrap(), kept);
        let mode = std::fs::metadata(dir.path().join(KEY)).unwrap().permissions();
        assert_eq!(std::os::unix::fs::PermissionsExt::mode(&mode) & 0o777, 0o600);
        let more = vec!["localhost".to_string(), "192.168.1.20".to_string()];
        assert!(load_or_create(dir.path(), &more).unwrap().created);
        // A damaged certificate is an error that says what to do.
        std::fs::write(dir.path().join(CERTIFICATE), "-----BEGIN CERTIFICATE-----\nnot base64\n").unwrap();
        let error = load_or_create(dir.path(), &more).err().unwrap();
        assert!(error.contains("delete"), "{error}");
    }
}
