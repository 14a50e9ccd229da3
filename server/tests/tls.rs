//! TLS on both APIs with certificates the test generates (rcgen): gRPC and
//! HTTP over TLS, client certificates, plaintext to a TLS port, bad files.

use std::path::{Path, PathBuf};

use rustls::pki_types::pem::PemObject;

use rth_proto::v1 as pb;
use tonic::transport::{Certificate, Channel, ClientTlsConfig, Identity};

mod common;
use common::{TestServer, HOME_STATE};

/// A CA, a server certificate for 127.0.0.1 and localhost, and a client
/// certificate, all signed by the CA; PEM files in a temporary directory.
struct Pki {
    dir: tempfile::TempDir,
    ca: String,
    client_cert: String,
    client_key: String,
}

impl Pki {
    fn new() -> Self {
        let ca_key = rcgen::KeyPair::generate().unwrap();
        let mut ca_params = rcgen::CertificateParams::new(Vec::<String>::new()).unwrap();
        ca_params.is_ca = rcgen::IsCa::Ca(rcgen::BasicConstraints::Unconstrained);
        let ca = ca_params.self_signed(&ca_key).unwrap();
        let leaf = |names: Vec<String>| {
            let key = rcgen::KeyPair::generate().unwrap();
            let cert = rcgen::CertificateParams::new(names)
                .unwrap()
                .signed_by(&key, &ca, &ca_key)
                .unwrap();
            (cert.pem(), key.serialize_pem())
        };
        let (server_cert, server_key) = leaf(vec!["localhost".into(), "127.0.0.1".into()]);
        let (client_cert, client_key) = leaf(vec!["robot-7".into()]);
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("ca.pem"), ca.pem()).unwrap();
        std::fs::write(dir.path().join("server.pem"), &server_cert).unwrap();
        std::fs::write(dir.path().join("server.key"), &server_key).unwrap();
        Self {
            dir,
            ca: ca.pem(),
            client_cert,
            client_key,
        }
    }

    fn path(&self, name: &str) -> PathBuf {
        self.dir.path().join(name)
    }

    async fn server(&self, client_ca: bool) -> TestServer {
        let (cert, key, ca) = (
            self.path("server.pem"),
            self.path("server.key"),
            self.path("ca.pem"),
        );
        TestServer::start(move |cfg| {
            cfg.tls_cert = Some(cert);
            cfg.tls_key = Some(key);
            cfg.tls_client_ca = client_ca.then_some(ca);
        })
        .await
    }

    fn grpc_tls(&self, with_client_cert: bool) -> ClientTlsConfig {
        let tls = ClientTlsConfig::new()
            .ca_certificate(Certificate::from_pem(&self.ca))
            .domain_name("localhost");
        if with_client_cert {
            tls.identity(Identity::from_pem(&self.client_cert, &self.client_key))
        } else {
            tls
        }
    }

    fn http(&self, with_client_cert: bool) -> reqwest::Client {
        let mut builder = reqwest::Client::builder()
            .add_root_certificate(reqwest::Certificate::from_pem(self.ca.as_bytes()).unwrap());
        if with_client_cert {
            let pem = format!("{}{}", self.client_cert, self.client_key);
            builder = builder.identity(reqwest::Identity::from_pem(pem.as_bytes()).unwrap());
        }
        builder.build().unwrap()
    }
}

async fn grpc_over_tls(addr: std::net::SocketAddr, tls: ClientTlsConfig) -> Result<String, String> {
    let channel = Channel::from_shared(format!("https://localhost:{}", addr.port()))
        .unwrap()
        .tls_config(tls)
        .map_err(|e| e.to_string())?
        .connect()
        .await
        .map_err(|e| format!("{e:?}"))?;
    let mut client = pb::policy_client::PolicyClient::new(channel);
    let model = client
        .get_model(pb::GetModelRequest {})
        .await
        .map_err(|e| e.to_string())?;
    let step = client
        .step(pb::StepRequest {
            session_id: "tls-robot".into(),
            task: "pick the red cube".into(),
            frame: Some(pb::Frame {
                image: Some(pb::frame::Image::Encoded(FRAME.to_vec())),
            }),
            state: HOME_STATE.to_vec(),
            ..Default::default()
        })
        .await
        .map_err(|e| e.to_string())?;
    assert_eq!(step.into_inner().action.len(), 8);
    Ok(model.into_inner().name)
}

const FRAME: &[u8] = include_bytes!("../../models/tests/fixtures/tabletop.png");

fn https(t: &TestServer, path: &str) -> String {
    format!("https://127.0.0.1:{}{path}", t.server.http_addr.port())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn both_apis_serve_over_tls_and_plaintext_is_told_to_use_it() {
    let pki = Pki::new();
    let t = pki.server(false).await;
    assert_eq!(
        grpc_over_tls(t.server.grpc_addr, pki.grpc_tls(false)).await,
        Ok("rth-tabletop".to_string())
    );
    let r = pki
        .http(false)
        .get(https(&t, "/v1/model"))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    assert_eq!(r.version(), reqwest::Version::HTTP_2, "ALPN offers h2");

    let plain = reqwest::get(t.url("/healthz")).await.unwrap();
    assert_eq!(plain.status(), 400);
    assert!(plain.text().await.unwrap().contains("speaks TLS"));
    let err = common::plaintext_get_model(t.server.grpc_addr)
        .await
        .expect_err("plaintext gRPC to a TLS port fails");
    // The GOAWAY's debug data, or the close when tonic sees it first.
    assert!(
        err.contains("speaks TLS") || err.contains("connection closed"),
        "{err}"
    );
    // Still serving TLS after the plaintext attempts.
    assert!(grpc_over_tls(t.server.grpc_addr, pki.grpc_tls(false))
        .await
        .is_ok());
    t.server.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn with_a_client_ca_only_clients_with_its_certificates_get_in() {
    let pki = Pki::new();
    let t = pki.server(true).await;
    assert!(grpc_over_tls(t.server.grpc_addr, pki.grpc_tls(true))
        .await
        .is_ok());
    assert!(
        grpc_over_tls(t.server.grpc_addr, pki.grpc_tls(false))
            .await
            .is_err(),
        "no client certificate, no gRPC"
    );
    let ok = pki
        .http(true)
        .get(https(&t, "/healthz"))
        .send()
        .await
        .unwrap();
    assert_eq!(ok.status(), 200);
    assert!(
        pki.http(false)
            .get(https(&t, "/healthz"))
            .send()
            .await
            .is_err(),
        "no client certificate, no HTTP"
    );
    t.server.shutdown().await;
}

/// Opens a TLS connection to `addr` with `config`, reads a whole `/healthz`
/// reply over it (so anything the server sent after its handshake has been
/// processed), and says whether the handshake resumed an earlier session.
async fn handshake_kind(
    addr: std::net::SocketAddr,
    config: std::sync::Arc<rustls::ClientConfig>,
) -> rustls::HandshakeKind {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let tcp = tokio::net::TcpStream::connect(addr).await.unwrap();
    let name = rustls::pki_types::ServerName::try_from("localhost").unwrap();
    let mut tls = tokio_rustls::TlsConnector::from(config)
        .connect(name, tcp)
        .await
        .unwrap();
    tls.write_all(b"GET /healthz HTTP/1.1\r\nHost: localhost\r\nConnection: close\r\n\r\n")
        .await
        .unwrap();
    let mut reply = Vec::new();
    // The server closes without close_notify; what was read is enough.
    let _ = tls.read_to_end(&mut reply).await;
    assert!(reply.starts_with(b"HTTP/1.1 200"), "{reply:?}");
    tls.get_ref().1.handshake_kind().unwrap()
}

// Python clients such as openpi-client's (websockets' sync client) read a TLS
// socket on one thread while another writes to it; OpenSSL is not safe for
// that when the reading thread is handling post-handshake messages, and
// TLS 1.3 session tickets sent just as the client writes its first request
// made one handshake in a few hundred time out or corrupt the client's heap.
// The server therefore sends no tickets, and no connection resumes.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_server_sends_no_session_tickets_so_nothing_resumes() {
    let pki = Pki::new();
    let t = pki.server(false).await;
    let mut roots = rustls::RootCertStore::empty();
    let ca = rustls::pki_types::CertificateDer::pem_slice_iter(pki.ca.as_bytes())
        .next()
        .unwrap()
        .unwrap();
    roots.add(ca).unwrap();
    #[allow(deprecated)]
    let provider = std::sync::Arc::new(rustls::crypto::ring::default_provider());
    let config = std::sync::Arc::new(
        rustls::ClientConfig::builder_with_provider(provider)
            .with_safe_default_protocol_versions()
            .unwrap()
            .with_root_certificates(roots)
            .with_no_client_auth(),
    );
    for _ in 0..2 {
        assert_eq!(
            handshake_kind(t.server.http_addr, config.clone()).await,
            rustls::HandshakeKind::Full
        );
    }
    t.server.shutdown().await;
}

async fn start_error(configure: impl FnOnce(&mut rth_server::config::ServerConfig)) -> String {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = rth_server::config::ServerConfig::for_tests(dir.path().join("c.rthc"));
    configure(&mut cfg);
    match rth_server::start(cfg).await {
        Ok(_) => panic!("started with a bad TLS configuration"),
        Err(e) => format!("{e:#}"),
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_tls_files_and_flags_are_named() {
    let pki = Pki::new();
    let p = |n: &str| pki.path(n);
    let missing = start_error(|c| c.tls_cert = Some(p("server.pem"))).await;
    assert!(missing.contains("--tls-cert: needs --tls-key"), "{missing}");
    let ca_alone = start_error(|c| c.tls_client_ca = Some(p("ca.pem"))).await;
    assert!(ca_alone.contains("--tls-client-ca"), "{ca_alone}");
    let absent = start_error(|c| {
        c.tls_cert = Some(p("nowhere.pem"));
        c.tls_key = Some(p("server.key"));
    })
    .await;
    assert!(
        absent.contains("--tls-cert") && absent.contains("nowhere.pem"),
        "{absent}"
    );
    let swapped = start_error(|c| {
        c.tls_cert = Some(p("server.key"));
        c.tls_key = Some(p("server.pem"));
    })
    .await;
    assert!(swapped.contains("--tls-cert"), "{swapped}");
    assert!(Path::new(&p("ca.pem")).exists());
}
