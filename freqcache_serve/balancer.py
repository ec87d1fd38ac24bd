"""Several ``freqcache serve`` processes (one per GPU) behind nginx, each session routed to the
replica that holds it: a replica started with ``--replica NAME`` issues session ids beginning
``NAME.``, and nginx reads the prefix of the request's ``X-Session-Id`` header. A request without
one (``POST /v1/sessions``, a one-off chat request, ``/health``) goes to any replica, round robin.
Behind the balancer a client sends the session in that header (nginx does not read JSON bodies);
the OpenAI route also takes it in ``user``, and refuses the two when they differ."""

from __future__ import annotations

import re

from freqcache_hf.errors import FreqCacheError

ADDRESS = re.compile(r"(?:\d{1,3}(?:\.\d{1,3}){3}|\[[0-9a-fA-F:]+\]|[A-Za-z0-9.-]+):\d{1,5}")


def nginx_config(listen: str, replicas: dict[str, str], max_body: str = "32m", pid_dir: str = "/tmp") -> str:
    """An nginx.conf (run in the foreground: ``nginx -c FILE -p DIR``) listening on ``listen``
    (``HOST:PORT``) before ``replicas`` (name to ``HOST:PORT``)."""
    for name, address in {"listen": listen, **replicas}.items():
        if not ADDRESS.fullmatch(address):
            raise FreqCacheError(f"{name}: expected HOST:PORT, got {address!r}")
    for name in replicas:
        if not re.fullmatch(r"[a-z0-9-]{1,16}", name):
            raise FreqCacheError(f"replica name {name!r}: 1 to 16 of a-z, 0-9 and -")
    routes = "\n".join(f"        ~^{re.escape(name)}\\. {address};" for name, address in replicas.items())
    pool = "\n".join(f"        server {address};" for address in replicas.values())
    return f"""daemon off;
pid {pid_dir}/nginx.pid;
error_log stderr warn;
events {{ worker_connections 1024; }}
http {{
    access_log off;
    client_body_temp_path {pid_dir}/body;
    proxy_temp_path {pid_dir}/proxy;
    map $http_x_session_id $replica {{
{routes}
        default freqcache_pool;
    }}
    upstream freqcache_pool {{
{pool}
    }}
    server {{
        listen {listen};
        client_max_body_size {max_body};
        location / {{
            proxy_pass http://$replica;
            proxy_read_timeout 600s;
            # Bodies and answers pass through without temporary files (nginx's workers may not
            # write where its master was started).
            proxy_request_buffering off;
            proxy_buffering off;
            client_body_buffer_size 1m;
            proxy_set_header Host $host;
        }}
    }}
}}
"""
