# The replicas, hashed on the session id (x-rth-session, which the Python and Rust
# clients send); adding or removing a replica moves only the sessions that hashed
# to it. Included by rth.conf and rth-tls.conf.
upstream rth_grpc {
    hash $http_x_rth_session consistent;
    server rth-0:50051 max_fails=1 fail_timeout=10s;
    server rth-1:50051 max_fails=1 fail_timeout=10s;
    keepalive 32;
}

upstream rth_http {
    hash $http_x_rth_session consistent;
    server rth-0:8080 max_fails=1 fail_timeout=10s;
    server rth-1:8080 max_fails=1 fail_timeout=10s;
    keepalive 32;
}
