//! `cusgail tls make-ca`: a CA of one's own and a server certificate it
//! signs, for TLS between hosts (`cusgail_proto::tls`) when no company CA is
//! at hand. Replay and the learner present the server certificate
//! (`--tls-cert`, `--tls-key`); every client trusts the CA (`--tls-ca`).

use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use clap::{Args, Subcommand};
use rcgen::{
    BasicConstraints, CertificateParams, DistinguishedName, DnType, ExtendedKeyUsagePurpose, IsCa, Issuer, KeyPair,
    KeyUsagePurpose,
};

#[derive(Subcommand)]
pub enum TlsCommand {
    /// Write ca.pem, ca-key.pem, server.pem and server-key.pem into a folder.
    MakeCa(MakeCaArgs),
}

#[derive(Args)]
pub struct MakeCaArgs {
    /// The folder to write into (created if missing).
    #[arg(long)]
    out: PathBuf,
    /// Host names and IP addresses the server certificate is valid for:
    /// every name by which a client reaches replay or the learner.
    #[arg(long, value_delimiter = ',', default_value = "localhost,127.0.0.1")]
    names: Vec<String>,
    /// Days the certificates are valid, from now.
    #[arg(long, default_value_t = 365)]
    days: u32,
    /// Replace certificates already in the folder (otherwise refused).
    #[arg(long)]
    force: bool,
}

pub fn run(command: TlsCommand) -> Result<()> {
    match command {
        TlsCommand::MakeCa(args) => make_ca(&args),
    }
}

const FILES: [&str; 4] = ["ca.pem", "ca-key.pem", "server.pem", "server-key.pem"];

fn make_ca(args: &MakeCaArgs) -> Result<()> {
    if args.names.iter().any(|n| n.trim().is_empty()) {
        bail!("--names: give one or more host names or IP addresses, comma-separated");
    }
    if args.days == 0 {
        bail!("--days must be at least 1");
    }
    std::fs::create_dir_all(&args.out).with_context(|| format!("creating {}", args.out.display()))?;
    if !args.force
        && let Some(existing) = FILES.iter().map(|f| args.out.join(f)).find(|p| p.exists())
    {
        bail!("{} exists: pass --force to replace the certificates in {}", existing.display(), args.out.display());
    }
    let now = time::OffsetDateTime::now_utc();
    let until = now + time::Duration::days(i64::from(args.days));
    let named = |name: &str| {
        let mut dn = DistinguishedName::new();
        dn.push(DnType::CommonName, name);
        dn
    };

    let mut ca = CertificateParams::new(Vec::<String>::new())?;
    ca.distinguished_name = named("Cusgail test CA");
    ca.is_ca = IsCa::Ca(BasicConstraints::Constrained(0));
    ca.key_usages = vec![KeyUsagePurpose::KeyCertSign, KeyUsagePurpose::CrlSign];
    (ca.not_before, ca.not_after) = (now, until);
    let ca_key = KeyPair::generate()?;
    let ca_cert = ca.self_signed(&ca_key)?;

    let mut server = CertificateParams::new(args.names.clone()).context("--names")?;
    server.distinguished_name = named(&args.names[0]);
    server.key_usages = vec![KeyUsagePurpose::DigitalSignature, KeyUsagePurpose::KeyEncipherment];
    server.extended_key_usages = vec![ExtendedKeyUsagePurpose::ServerAuth];
    (server.not_before, server.not_after) = (now, until);
    let server_key = KeyPair::generate()?;
    let server_cert = server.signed_by(&server_key, &Issuer::new(ca, &ca_key))?;

    write(&args.out.join("ca.pem"), &ca_cert.pem(), 0o644)?;
    write(&args.out.join("ca-key.pem"), &ca_key.serialize_pem(), 0o600)?;
    write(&args.out.join("server.pem"), &server_cert.pem(), 0o644)?;
    write(&args.out.join("server-key.pem"), &server_key.serialize_pem(), 0o600)?;
    println!(
        "wrote {dir}/ca.pem (give clients --tls-ca), {dir}/server.pem and {dir}/server-key.pem \
         (give replay and the learner --tls-cert, --tls-key) for {names}, valid {days} days; \
         {dir}/ca-key.pem signs more",
        dir = args.out.display(),
        names = args.names.join(", "),
        days = args.days
    );
    Ok(())
}

/// Writes `text` to `path` with `mode`, keys never readable by others even
/// for a moment.
fn write(path: &Path, text: &str, mode: u32) -> Result<()> {
    use std::os::unix::fs::OpenOptionsExt;
    let _ = std::fs::remove_file(path);
    let mut file = std::fs::OpenOptions::new()
        .write(true)
        .create_new(true)
        .mode(mode)
        .open(path)
        .with_context(|| format!("writing {}", path.display()))?;
    file.write_all(text.as_bytes()).with_context(|| format!("writing {}", path.display()))
}
