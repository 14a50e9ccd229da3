# Inside a location with proxy_pass to rth_http.
proxy_http_version 1.1;
proxy_set_header Connection "";
proxy_next_upstream error timeout;
proxy_next_upstream_tries 2;
proxy_connect_timeout 1s;
proxy_buffering off;  # server-sent events of the watch endpoint
proxy_read_timeout 1h;
