"""Print an nginx.conf that puts several `freqcache serve --replica NAME` processes behind one
address, each session routed to its replica (freqcache_serve.balancer; docs/serve.md).

    python scripts/nginx_balancer.py --listen 127.0.0.1:8000 gpu0=127.0.0.1:8001 gpu1=127.0.0.1:8002 > nginx.conf
    nginx -c "$PWD/nginx.conf" -p "$PWD"
"""

from __future__ import annotations

import argparse
import sys

from freqcache_hf.errors import FreqCacheError
from freqcache_serve.balancer import nginx_config


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--listen", default="127.0.0.1:8000", help="HOST:PORT the balancer listens on")
    parser.add_argument("--temp-dir", default="/tmp", help="nginx's pid file and temporary files go here")
    parser.add_argument("replicas", nargs="+", metavar="NAME=HOST:PORT", help="each replica, by its --replica name")
    args = parser.parse_args()
    try:
        if any("=" not in item for item in args.replicas):
            raise ValueError("each replica is NAME=HOST:PORT")
        replicas = dict(item.split("=", 1) for item in args.replicas)
        print(nginx_config(args.listen, replicas, pid_dir=args.temp_dir), end="")
    except (ValueError, FreqCacheError) as error:
        print(f"error: {error}", file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    main()
