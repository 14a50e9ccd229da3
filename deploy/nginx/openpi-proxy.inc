# Inside `location = /v1/openpi` with proxy_pass to rth_http. A websocket is one
# session, so it stays on the replica it reached; nginx passes the upgrade on.
proxy_http_version 1.1;
proxy_set_header Upgrade $http_upgrade;
proxy_set_header Connection "upgrade";
proxy_connect_timeout 1s;
proxy_read_timeout 1h;
proxy_send_timeout 1h;
