"""A depth_server of this build on a free loopback port, for the scripts that measure one
(soak.py, idle_sessions.py, faults.py): started, waited for until it accepts connections, its RSS
read, stopped (SIGTERM: a drain) or killed (SIGKILL). A restart takes the same `port`.

    with LocalServer(build_dir, ["--config=..."], log_path) as server:
        channel = grpc.insecure_channel(f"127.0.0.1:{server.port}")
"""
import os
import socket
import subprocess
import time


def free_port():
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def rss_mb(pid):
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return 0.0


class LocalServer:
    def __init__(self, build, args, log_path, start_timeout_s=60, port=None, nofile=None):
        """`nofile`: the server's descriptor limit (soft and hard), as `prlimit --nofile` sets it."""
        self.port = port or free_port()
        self.log_path = log_path
        self._log = open(log_path, "w")

        def limit_descriptors():
            import resource
            resource.setrlimit(resource.RLIMIT_NOFILE, (nofile, nofile))

        self.process = subprocess.Popen(
            [os.path.join(build, "server", "depth_server"), f"--listen=127.0.0.1:{self.port}", *args],
            stdout=self._log, stderr=subprocess.STDOUT, preexec_fn=limit_descriptors if nofile else None)
        deadline = time.monotonic() + start_timeout_s
        while True:
            try:
                with socket.create_connection(("127.0.0.1", self.port), timeout=1):
                    return
            except OSError:
                if time.monotonic() > deadline or self.process.poll() is not None:
                    self.stop()
                    raise RuntimeError(f"depth_server did not start (see {log_path})")
                time.sleep(0.2)

    @property
    def pid(self):
        return self.process.pid

    def rss_mb(self):
        return rss_mb(self.process.pid)

    def alive(self):
        return self.process.poll() is None

    def stop(self):
        """SIGTERM (the server drains), SIGKILL after 30 s; returns the exit code."""
        if self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()
        self._log.close()
        return self.process.returncode

    def kill(self):
        """SIGKILL: no drain, no snapshot."""
        self.process.kill()
        self.process.wait()
        self._log.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.stop()
