//! TLS on every listener with rustls (ring provider): the server's
//! certificate chain and key from PEM files and, for robot fleets, client
//! certificates verified against a CA. A connection whose first byte is not
//! a TLS handshake is told, in its listener's protocol, to use TLS.

use std::io;
use std::path::{Path, PathBuf};
use std::pin::Pin;
use std::sync::Arc;
use std::task::{Context, Poll};

use rustls::pki_types::pem::PemObject;
use rustls::pki_types::{CertificateDer, PrivateKeyDer};
use rustls::server::WebPkiClientVerifier;
use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio_rustls::server::TlsStream;
use tokio_rustls::TlsAcceptor;

use crate::connections::{Connection, GrpcConnectInfo, Protocol};
use crate::metrics::CONNECTIONS_CLOSED;

/// The PEM files TLS is configured from.
#[derive(Debug, Clone)]
pub struct TlsFiles {
    /// The server's certificate chain, leaf first.
    pub cert: PathBuf,
    /// The server's private key (PKCS#8, PKCS#1 or SEC1).
    pub key: PathBuf,
    /// When set, clients must present a certificate signed by one of these CAs.
    pub client_ca: Option<PathBuf>,
}

#[derive(Debug, thiserror::Error)]
pub enum TlsError {
    #[error("{flag} {}: {reason}", path.display())]
    File {
        flag: &'static str,
        path: PathBuf,
        reason: String,
    },
    #[error("--tls-cert / --tls-key: {0}")]
    Config(#[from] rustls::Error),
}

/// The acceptors of the HTTP listeners (HTTP/2 or HTTP/1.1 by ALPN) and of
/// the gRPC listener (HTTP/2 only).
#[derive(Clone)]
pub struct Tls {
    http: TlsAcceptor,
    grpc: TlsAcceptor,
}

impl Tls {
    pub fn load(files: &TlsFiles) -> Result<Self, TlsError> {
        Ok(Self {
            http: TlsAcceptor::from(server_config(files, &[b"h2", b"http/1.1"])?),
            grpc: TlsAcceptor::from(server_config(files, &[b"h2"])?),
        })
    }

    pub fn acceptor(&self, protocol: Protocol) -> &TlsAcceptor {
        match protocol {
            Protocol::Http => &self.http,
            Protocol::Grpc => &self.grpc,
        }
    }
}

fn file_error(flag: &'static str, path: &Path, reason: impl ToString) -> TlsError {
    TlsError::File {
        flag,
        path: path.to_path_buf(),
        reason: reason.to_string(),
    }
}

fn read_certs(flag: &'static str, path: &Path) -> Result<Vec<CertificateDer<'static>>, TlsError> {
    let certs = CertificateDer::pem_file_iter(path)
        .map_err(|e| file_error(flag, path, e))?
        .collect::<Result<Vec<_>, _>>()
        .map_err(|e| file_error(flag, path, e))?;
    if certs.is_empty() {
        return Err(file_error(flag, path, "has no CERTIFICATE block"));
    }
    Ok(certs)
}

fn server_config(files: &TlsFiles, alpn: &[&[u8]]) -> Result<Arc<rustls::ServerConfig>, TlsError> {
    // ring has no post-quantum key exchange (hence the deprecation), but
    // aws-lc-rs, which has, needs cmake and a C toolchain to build.
    #[allow(deprecated)]
    let provider = Arc::new(rustls::crypto::ring::default_provider());
    let builder = rustls::ServerConfig::builder_with_provider(provider.clone())
        .with_safe_default_protocol_versions()?;
    let builder = match &files.client_ca {
        Some(path) => {
            let mut roots = rustls::RootCertStore::empty();
            for ca in read_certs("--tls-client-ca", path)? {
                roots
                    .add(ca)
                    .map_err(|e| file_error("--tls-client-ca", path, e))?;
            }
            let verifier = WebPkiClientVerifier::builder_with_provider(Arc::new(roots), provider)
                .build()
                .map_err(|e| file_error("--tls-client-ca", path, e))?;
            builder.with_client_cert_verifier(verifier)
        }
        None => builder.with_no_client_auth(),
    };
    let certs = read_certs("--tls-cert", &files.cert)?;
    let key = PrivateKeyDer::from_pem_file(&files.key)
        .map_err(|e| file_error("--tls-key", &files.key, e))?;
    let mut config = builder.with_single_cert(certs, key)?;
    config.alpn_protocols = alpn.iter().map(|p| p.to_vec()).collect();
    // No TLS 1.3 session tickets, so no resumption: a ticket that reaches a
    // Python client (openpi-client's websockets) while one thread reads the
    // socket and another writes its first request races inside OpenSSL.
    config.send_tls13_tickets = 0;
    Ok(Arc::new(config))
}

/// The first byte of every TLS connection: a handshake record.
const TLS_HANDSHAKE: u8 = 0x16;

/// A connection as it is served: as accepted, or inside TLS.
pub enum Served {
    Plain(Connection),
    Tls(Box<TlsStream<Connection>>),
}

impl Served {
    fn connection(&self) -> &Connection {
        match self {
            Served::Plain(c) => c,
            Served::Tls(s) => s.get_ref().0,
        }
    }
}

/// Completes the TLS handshake when `tls` is on. A peer that speaks
/// plaintext to a TLS listener is told to use TLS and the connection closed;
/// a failed handshake closes it. Either way the error says why.
pub async fn establish(
    connection: Connection,
    tls: Option<&Tls>,
    protocol: Protocol,
) -> io::Result<Served> {
    let Some(tls) = tls else {
        return Ok(Served::Plain(connection));
    };
    if connection.first_byte().await? != TLS_HANDSHAKE {
        metrics::counter!(CONNECTIONS_CLOSED, "reason" => "tls_required").increment(1);
        let hint = match protocol {
            Protocol::Http => "this port speaks TLS: use https://",
            Protocol::Grpc => "this port speaks TLS: connect with TLS (grpcurl without -plaintext)",
        };
        connection.refuse_plaintext(protocol, hint.into()).await;
        return Err(io::Error::new(io::ErrorKind::InvalidData, hint));
    }
    match tls.acceptor(protocol).accept(connection).await {
        Ok(stream) => Ok(Served::Tls(Box::new(stream))),
        Err(e) => {
            metrics::counter!(CONNECTIONS_CLOSED, "reason" => "tls_handshake").increment(1);
            Err(e)
        }
    }
}

impl AsyncRead for Served {
    fn poll_read(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<io::Result<()>> {
        match self.get_mut() {
            Served::Plain(c) => Pin::new(c).poll_read(cx, buf),
            Served::Tls(s) => Pin::new(s.as_mut()).poll_read(cx, buf),
        }
    }
}

impl AsyncWrite for Served {
    fn poll_write(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &[u8],
    ) -> Poll<io::Result<usize>> {
        match self.get_mut() {
            Served::Plain(c) => Pin::new(c).poll_write(cx, buf),
            Served::Tls(s) => Pin::new(s.as_mut()).poll_write(cx, buf),
        }
    }

    fn poll_write_vectored(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[io::IoSlice<'_>],
    ) -> Poll<io::Result<usize>> {
        match self.get_mut() {
            Served::Plain(c) => Pin::new(c).poll_write_vectored(cx, bufs),
            Served::Tls(s) => Pin::new(s.as_mut()).poll_write_vectored(cx, bufs),
        }
    }

    fn is_write_vectored(&self) -> bool {
        match self {
            Served::Plain(c) => c.is_write_vectored(),
            Served::Tls(s) => s.is_write_vectored(),
        }
    }

    fn poll_flush(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        match self.get_mut() {
            Served::Plain(c) => Pin::new(c).poll_flush(cx),
            Served::Tls(s) => Pin::new(s.as_mut()).poll_flush(cx),
        }
    }

    fn poll_shutdown(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        match self.get_mut() {
            Served::Plain(c) => Pin::new(c).poll_shutdown(cx),
            Served::Tls(s) => Pin::new(s.as_mut()).poll_shutdown(cx),
        }
    }
}

impl tonic::transport::server::Connected for Served {
    type ConnectInfo = GrpcConnectInfo;

    fn connect_info(&self) -> Self::ConnectInfo {
        self.connection().connect_info()
    }
}
