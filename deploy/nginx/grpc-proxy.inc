# Inside a location with grpc_pass to rth_grpc.
# A replica that refuses the connection or drops it before answering: try the next
# one. A step the replica did answer is never repeated.
grpc_next_upstream error timeout;
grpc_next_upstream_tries 2;
grpc_connect_timeout 1s;
# StreamSteps and WatchSession stay open for an episode or a shift.
grpc_read_timeout 1h;
grpc_send_timeout 1h;
