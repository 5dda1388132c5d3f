"""``atlas-cueing certs DIR``: a small certificate authority and one certificate per stage,
made with openssl, for zenoh's mutual TLS (docs/deploy.md has the same steps by hand).

Every identity is a certificate's common name: the router is ``router``, each stage its
own name (``source``, ``cueing``, ``kinematics``, ``api``), and ``operator`` a read-only
identity for an operator's laptop (``echo``, a dashboard). The router's access control
(:func:`atlas_cueing_services.zsession.access_control`) grants each name what it may put.
Keys are P-256 (PKCS#8), readable by their owner only; the CA key stays in DIR: keep it
off the platform's machines once the certificates are made.
"""

from __future__ import annotations

import ipaddress
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

from atlas_cueing.keys import STAGES

#: Identities a default ``certs`` run makes: the router, the stages, a read-only operator.
IDENTITIES = ("router", *STAGES, "operator")
DEFAULT_ROUTER_HOSTS = ("localhost", "127.0.0.1")


class CertError(RuntimeError):
    """openssl is missing or failed; the message says which step."""


def _openssl(*args: str, cwd: Path) -> None:
    exe = shutil.which("openssl")
    if exe is None:
        raise CertError("certs: openssl is not installed (apt-get install openssl)")
    r = subprocess.run([exe, *args], cwd=cwd, capture_output=True, text=True)
    if r.returncode != 0:
        raise CertError(f"certs: openssl {args[0]} failed: {r.stderr.strip()}")


def _san(hosts: list[str]) -> str:
    out = []
    for h in hosts:
        try:
            ipaddress.ip_address(h)
            out.append(f"IP:{h}")
        except ValueError:
            out.append(f"DNS:{h}")
    return ",".join(out)


def make_ca(directory: Path, days: int = 3650) -> None:
    """``ca.pem`` and ``ca.key`` in ``directory`` unless there already."""
    if (directory / "ca.pem").exists() and (directory / "ca.key").exists():
        return
    _openssl("req", "-x509", "-new", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes",
             "-keyout", "ca.key", "-out", "ca.pem", "-days", str(days), "-subj", "/CN=atlas-cueing CA",
             "-addext", "basicConstraints=critical,CA:TRUE", "-addext", "keyUsage=critical,keyCertSign,cRLSign",
             cwd=directory)
    os.chmod(directory / "ca.key", 0o600)


def make_cert(directory: Path, name: str, hosts: list[str] | None = None, days: int = 825) -> Path:
    """``NAME.pem``/``NAME.key`` signed by the CA in ``directory``, common name ``NAME``.
    ``hosts`` (the router's) become subject alternative names: what a connecting stage
    checks the router's name against (``verify_name_on_connect``)."""
    if not name or not all(c.isalnum() or c in "-_." for c in name):
        raise CertError(f"certs: identity {name!r} must be letters, digits, '-', '_' or '.'")
    ext = ["basicConstraints=critical,CA:FALSE", "keyUsage=critical,digitalSignature",
           "extendedKeyUsage=serverAuth,clientAuth", f"subjectAltName={_san(hosts or [name])}"]
    with tempfile.TemporaryDirectory() as tmp:
        extfile = Path(tmp) / "ext.cnf"
        extfile.write_text("\n".join(ext) + "\n")
        csr = Path(tmp) / f"{name}.csr"
        _openssl("req", "-new", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes",
                 "-keyout", f"{name}.key", "-out", str(csr), "-subj", f"/CN={name}", cwd=directory)
        os.chmod(directory / f"{name}.key", 0o600)
        _openssl("x509", "-req", "-in", str(csr), "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial",
                 "-days", str(days), "-out", f"{name}.pem", "-extfile", str(extfile), cwd=directory)
    return directory / f"{name}.pem"


def make_all(directory: Path, router_hosts: list[str] | None = None, identities: list[str] | None = None,
             days: int = 825) -> list[Path]:
    """The CA (kept if present) and a certificate for every identity (remade)."""
    directory.mkdir(parents=True, exist_ok=True)
    os.chmod(directory, 0o700)
    make_ca(directory)
    hosts = list(dict.fromkeys([*DEFAULT_ROUTER_HOSTS, *(router_hosts or [])]))
    out = []
    for name in identities or IDENTITIES:
        out.append(make_cert(directory, name, hosts if name == "router" else None, days))
    return out


def cmd_certs(args) -> int:
    try:
        made = make_all(Path(args.dir), args.router_host, args.identity or None, args.days)
    except CertError as err:
        print(err)
        return 1
    print(f"CA {Path(args.dir) / 'ca.pem'}; certificates: {', '.join(p.name for p in made)} "
          f"(router names: {', '.join(dict.fromkeys([*DEFAULT_ROUTER_HOSTS, *(args.router_host or [])]))})")
    return 0
