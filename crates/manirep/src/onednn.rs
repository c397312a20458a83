//! oneDNN without root: when the system has no `libdnnl.so.2`, `manirep setup onednn` (and
//! the quickstart, on its own) fetches Intel's `onednn-cpu-gomp` 2022.2.1 wheel from PyPI —
//! oneDNN 2.6 built against GNU OpenMP, the version the bindings are written for — checks its
//! SHA-256, and keeps `libdnnl.so.2` in manirep's data directory, where every manirep
//! process then finds it ([`manirep_dnnl::set_fallback`]).

use anyhow::{Context, Result, bail};
use sha2::{Digest, Sha256};
use std::io::Read as _;
use std::path::PathBuf;

/// The wheel, content-addressed on PyPI's file host (`MANIREP_ONEDNN_URL` points elsewhere,
/// e.g. a mirror; the checksum still has to match).
const WHEEL_URL: &str = "https://files.pythonhosted.org/packages/c6/83/6bff7807635cf05efde27c161f0aa37021d1f63443db2fc1273382e9f314/onednn_cpu_gomp-2022.2.1-py2.py3-none-manylinux1_x86_64.whl";
const WHEEL_SHA256: &str = "091357f4d66ebd6a391d4327e0bee2401597b30753f087222bb3559c1b4e625e";
const WHEEL_LIB: &str = "onednn_cpu_gomp-2022.2.1.data/data/lib/libdnnl.so.2";
const WHEEL_LICENSE: &str = "onednn_cpu_gomp-2022.2.1.data/data/share/doc/onednn/LICENSE";

/// Where the fetched library lives.
pub fn fetched_lib() -> PathBuf {
    manirep_bridge::python::data_dir()
        .join("onednn")
        .join("libdnnl.so.2")
}

/// The library a manirep process here loads, in [`manirep_dnnl::library`]'s order:
/// `MANIREP_DNNL_LIB`, the system's, the fetched copy; `None` when there is none yet.
pub fn chosen() -> Option<String> {
    if let Ok(p) = std::env::var("MANIREP_DNNL_LIB") {
        return Some(p);
    }
    if manirep_dnnl::probe(manirep_dnnl::SYSTEM).is_ok() {
        return Some(manirep_dnnl::SYSTEM.to_string());
    }
    let fetched = fetched_lib();
    fetched.exists().then(|| fetched.display().to_string())
}

/// Whether nothing needs fetching: `MANIREP_CONV=burn` is the user's choice, else a library
/// is there to load.
fn settled() -> bool {
    std::env::var("MANIREP_CONV").is_ok_and(|v| v == "burn") || chosen().is_some()
}

/// Fetch the library unless the system has one or it was fetched before; a failure (no
/// network) is a warning, and convolutions then take burn's kernels.
pub fn ensure() {
    if settled() {
        return;
    }
    eprintln!(
        "oneDNN (libdnnl.so.2) is not installed: fetching oneDNN 2.6 from PyPI (onednn-cpu-gomp 2022.2.1, 30 MB) into {} once (`manirep setup onednn` does this alone; MANIREP_CONV=burn skips it)",
        fetched_lib().display()
    );
    match fetch() {
        Ok(v) => eprintln!("oneDNN {}.{}.{} ready", v.0, v.1, v.2),
        Err(e) => eprintln!(
            "manirep: fetching oneDNN failed ({e:#}); convolutions use burn's 2-3x slower kernels"
        ),
    }
}

/// Download, check and unpack the wheel's library; returns its version.
pub fn fetch() -> Result<(i32, i32, i32)> {
    let url = std::env::var("MANIREP_ONEDNN_URL").unwrap_or_else(|_| WHEEL_URL.into());
    let wheel = download(&url)?;
    let digest = format!("{:x}", Sha256::digest(&wheel));
    if digest != WHEEL_SHA256 {
        bail!("{url}: SHA-256 {digest}, expected {WHEEL_SHA256}");
    }
    let mut zip = zip::ZipArchive::new(std::io::Cursor::new(wheel))
        .with_context(|| format!("{url}: not a wheel (zip)"))?;
    let dest = fetched_lib();
    let dir = dest.parent().expect("a file in a directory");
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    for (member, target) in [
        (WHEEL_LICENSE, dir.join("LICENSE")),
        (WHEEL_LIB, dest.clone()),
    ] {
        let mut bytes = Vec::new();
        zip.by_name(member)
            .with_context(|| format!("{url}: no {member}"))?
            .read_to_end(&mut bytes)?;
        // Written whole and renamed, so a killed fetch never leaves half a library.
        manirep_policy::checkpoint::write_atomic(&target, &bytes)?;
    }
    manirep_dnnl::probe(&dest.display().to_string()).map_err(anyhow::Error::msg)
}

fn download(url: &str) -> Result<Vec<u8>> {
    // The system's certificate store (it holds a proxy's or a company's authority where
    // there is one), and ring's cryptography: aws-lc-rs, rustls' default, needs a C build
    // that is slow on two cores, and ring lacking post-quantum key exchange (the
    // deprecation) does not matter for a download whose checksum is pinned.
    #[allow(deprecated)]
    let tls = ureq::tls::TlsConfig::builder()
        .root_certs(ureq::tls::RootCerts::PlatformVerifier)
        .unversioned_rustls_crypto_provider(std::sync::Arc::new(
            rustls::crypto::ring::default_provider(),
        ))
        .build();
    let agent: ureq::Agent = ureq::Agent::config_builder().tls_config(tls).build().into();
    let mut reply = agent
        .get(url)
        .call()
        .with_context(|| format!("downloading {url}"))?;
    reply
        .body_mut()
        .with_config()
        .limit(64 << 20)
        .read_to_vec()
        .with_context(|| format!("downloading {url}"))
}
