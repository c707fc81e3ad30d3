"""The lab's certificate authority and one certificate per Zenoh identity, made with the `openssl` CLI.

Identities are certificate common names (Zenoh's access control matches `cert_common_names`): one per process
kind and id, so an access-control rule can name exactly who may publish what (docs/deploy.md). No crypto is
written here: keys, requests and signatures are openssl's; this module only chooses names, validity and the
subject-alternative addresses each certificate must carry (Zenoh verifies the listener's address on connect).
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import shutil
import subprocess
import tempfile
from dataclasses import dataclass
from pathlib import Path

from services.interfaces.keys import check_id

CA_NAME = "orbitemu-lab-ca"
#: Identities allowed to operate (e-stop, gains, scenario control, sensor commands).
OPERATORS = ("dashboard", "operator")


@dataclass(frozen=True)
class Identity:
    """One certificate: its common name and the addresses (IP SANs) of the machine it runs on."""

    name: str
    addresses: tuple[str, ...]


def lab_identities(robots: list[str], sensors: list[str], simulator: str, control: str) -> list[Identity]:
    """Every identity of a two-computer lab: the simulator computer's ods/recorder/dashboard, the control
    computer's controllers and sensors (and `control-host`, all of them in one process), and the operator
    (`orbitemu ctl`, valid on either machine)."""
    for a in (simulator, control):
        ipaddress.ip_address(a)  # ValueError names the bad address
    sim = (simulator, "127.0.0.1")
    ctl = (control, "127.0.0.1")
    out = [Identity("ods", sim), Identity("recorder", sim), Identity("dashboard", sim)]
    out += [Identity(f"controller-{check_id(r, 'robot id')}", ctl) for r in robots]
    out += [Identity(f"ftsensor-{check_id(s, 'sensor id')}", ctl) for s in sensors]
    out.append(Identity("control-host", ctl))  # the control computer's nodes in one process (--one-process)
    out.append(Identity("operator", (simulator, control, "127.0.0.1")))
    return out


def _openssl(*args: str) -> str:
    exe = shutil.which("openssl")
    if exe is None:
        raise RuntimeError("openssl not found: install it (apt-get install openssl)")
    r = subprocess.run([exe, *args], capture_output=True, text=True, timeout=60)
    if r.returncode != 0:
        raise RuntimeError(f"openssl {args[0]} failed: {r.stderr.strip()}")
    return r.stdout


def make_ca(directory: Path, days: int = 3650) -> tuple[Path, Path]:
    """The lab CA (EC P-256, self-signed, may only sign certificates). Kept if it already exists."""
    directory.mkdir(parents=True, exist_ok=True)
    key, crt = directory / "ca.key", directory / "ca.crt"
    if key.exists() and crt.exists():
        return key, crt
    _openssl("req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes",
             "-keyout", str(key), "-out", str(crt), "-days", str(days), "-subj", f"/CN={CA_NAME}",
             "-addext", "basicConstraints=critical,CA:TRUE",
             "-addext", "keyUsage=critical,keyCertSign,cRLSign")
    key.chmod(0o600)
    return key, crt


def make_identity(directory: Path, ident: Identity, days: int = 825, force: bool = False) -> tuple[Path, Path]:
    """`<name>.key` + `<name>.crt` signed by the CA in `directory` (CN = name, IP SANs = its addresses, usable
    as TLS server and client: Zenoh peers both listen and connect). Kept if present unless `force`."""
    key, crt = directory / f"{ident.name}.key", directory / f"{ident.name}.crt"
    if key.exists() and crt.exists() and not force:
        return key, crt
    ca_key, ca_crt = directory / "ca.key", directory / "ca.crt"
    if not ca_key.exists():
        raise FileNotFoundError(f"{ca_key}: no lab CA here (run `orbitemu deploy certs` first)")
    san = ",".join(f"IP:{a}" for a in ident.addresses)
    with tempfile.TemporaryDirectory() as tmp:
        csr, ext = Path(tmp) / "req.csr", Path(tmp) / "ext.cnf"
        ext.write_text(
            "basicConstraints=critical,CA:FALSE\n"
            "keyUsage=critical,digitalSignature,keyEncipherment\n"
            "extendedKeyUsage=serverAuth,clientAuth\n"
            f"subjectAltName={san}\n"
        )
        _openssl("req", "-new", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes",
                 "-keyout", str(key), "-out", str(csr), "-subj", f"/CN={ident.name}")
        _openssl("x509", "-req", "-in", str(csr), "-CA", str(ca_crt), "-CAkey", str(ca_key), "-CAcreateserial",
                 "-out", str(crt), "-days", str(days), "-extfile", str(ext))
    key.chmod(0o640)
    return key, crt


def make_lab_certs(directory: Path, identities: list[Identity], days: int = 825, force: bool = False) -> list[Path]:
    """The CA (if missing) and every identity's certificate; returns the certificate paths."""
    make_ca(directory)
    return [make_identity(directory, i, days, force)[1] for i in identities]


@dataclass(frozen=True)
class CertInfo:
    """What `deploy check` reports about one certificate."""

    path: Path
    common_name: str
    not_after: dt.datetime
    verified: bool
    problem: str


def inspect(crt: Path, ca: Path) -> CertInfo:
    """Common name, expiry and whether the lab CA signed it."""
    try:
        subject = _openssl("x509", "-in", str(crt), "-noout", "-subject", "-nameopt", "multiline")
        cn = next((ln.split("=", 1)[1].strip() for ln in subject.splitlines() if "commonName" in ln), "")
        end = _openssl("x509", "-in", str(crt), "-noout", "-enddate").strip().split("=", 1)[1]
        not_after = dt.datetime.strptime(end, "%b %d %H:%M:%S %Y %Z").replace(tzinfo=dt.UTC)
    except (RuntimeError, StopIteration, ValueError) as err:
        return CertInfo(crt, "", dt.datetime.min.replace(tzinfo=dt.UTC), False, f"unreadable: {err}")
    try:
        _openssl("verify", "-CAfile", str(ca), str(crt))
        verified, problem = True, ""
    except RuntimeError as err:
        verified, problem = False, f"not signed by {ca}: {err}"
    if not_after < dt.datetime.now(dt.UTC):
        problem = problem or f"expired on {not_after:%Y-%m-%d}"
    return CertInfo(crt, cn, not_after, verified, problem)
