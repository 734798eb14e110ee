"""Credentials for the bus: a test certificate authority with one certificate per service identity, and
secret files read the careful way.

Identities are the services' names (`planner`, `arm`, `extractor`, ...): each certificate's common name
is the identity the router's access control (deploy/zenoh/) knows it by. The layout `d3f certs` writes:

    DIR/ca.pem                 the CA certificate every party trusts (public)
    DIR/ca-key.pem             the CA's private key (mode 0600: keep it off the robot, it signs identities)
    DIR/<identity>.pem         the identity's certificate, signed by the CA
    DIR/<identity>-key.pem     its private key (mode 0600)

The router's certificate (identity `router`) also names the host names and addresses clients dial
(subject alternative names), because clients check the router's name on connect.
"""

from __future__ import annotations

import datetime as _dt
import ipaddress
import os
import re
import stat
from pathlib import Path

from shared.files import atomic_write

CA_NAME = "ca"
ROUTER_IDENTITY = "router"
_IDENTITY = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]{0,62}$")


class SecretError(ValueError):
    """A secret (key, password file) that is missing or readable by others; names the file, never the secret."""


def certificate_problem(cert_file: str | Path, now: _dt.datetime | None = None) -> str:
    """Why the PEM certificate `cert_file` is not valid at `now` (default: this host's clock), "" when it is.
    Zenoh refuses such a certificate with nothing but a connect timeout; this says which file and when."""
    from cryptography import x509

    try:
        cert = x509.load_pem_x509_certificate(Path(cert_file).read_bytes())
    except (OSError, ValueError) as exc:
        return f"{cert_file} cannot be read as a PEM certificate ({type(exc).__name__})"
    now = now or _dt.datetime.now(_dt.timezone.utc)
    start, end = cert.not_valid_before_utc, cert.not_valid_after_utc
    stamp = "%Y-%m-%d %H:%M:%S UTC"
    if now < start:
        return (f"{cert_file} is not valid before {start.strftime(stamp)} (this host's clock says "
                f"{now.strftime(stamp)})")
    if now > end:
        return f"{cert_file} expired on {end.strftime(stamp)}"
    return ""


def _check_identity(name: str) -> str:
    if not isinstance(name, str) or not _IDENTITY.match(name) or name in (CA_NAME,):
        raise ValueError(f"identity {name!r} must be 1-63 letters, digits, '_', '-', '.', starting with a letter "
                         f"or digit, and not {CA_NAME!r}")
    return name


def cert_path(folder: str | Path, identity: str) -> Path:
    return Path(folder) / f"{_check_identity(identity)}.pem"


def key_path(folder: str | Path, identity: str) -> Path:
    return Path(folder) / f"{_check_identity(identity)}-key.pem"


def ca_path(folder: str | Path) -> Path:
    return Path(folder) / f"{CA_NAME}.pem"


def _write_private(path: Path, data: bytes) -> None:
    """Create `path` with mode 0600 from the start (no window in which it is world-readable)."""
    if path.exists():
        path.unlink()
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(data)


def _write_public(path: Path, data: bytes) -> None:
    """A certificate, complete or not at all (a reader never sees half a PEM)."""
    with atomic_write(path, "wb") as f:
        f.write(data)


def _san_entries(names):
    from cryptography import x509

    out = []
    for n in names:
        try:
            out.append(x509.IPAddress(ipaddress.ip_address(n)))
        except ValueError:
            out.append(x509.DNSName(n))
    return out


def make_certs(out: str | Path, identities: list[str], router_hosts: list[str] | None = None,
               days: int = 365, overwrite: bool = False) -> dict[str, Path]:
    """Write a fresh CA (or reuse the one in `out`) and a certificate + key per identity; returns
    {identity: certificate path} (the CA under "ca").

    Keys are ECDSA P-256. Each certificate's common name is its identity and its subject alternative names
    hold the identity too (peers dial services by name in compose); the router's also holds `router_hosts`
    (default: router, localhost, 127.0.0.1). An existing identity certificate is kept unless `overwrite`, or
    unless it is expired or not yet valid (then it is made again). A CA certificate that is not valid now is
    refused (ValueError): what it signs would be refused too.
    """
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    if days < 1:
        raise ValueError(f"days must be ≥ 1, got {days}")
    idents = [_check_identity(i) for i in identities]
    if not idents:
        raise ValueError("no identities given: name at least one service (e.g. router,planner,arm)")
    folder = Path(out)
    folder.mkdir(parents=True, exist_ok=True)
    now = _dt.datetime.now(_dt.timezone.utc)
    start, end = now - _dt.timedelta(minutes=5), now + _dt.timedelta(days=days)  # 5 min: clock skew
    pem = serialization.Encoding.PEM
    no_password = serialization.NoEncryption()
    pkcs8 = serialization.PrivateFormat.PKCS8

    ca_cert_file, ca_key_file = ca_path(folder), folder / f"{CA_NAME}-key.pem"
    # Made again: missing ones, and those no longer (or not yet) valid, which the router would refuse.
    todo = [i for i in idents if overwrite or not (cert_path(folder, i).is_file() and key_path(folder, i).is_file())
            or certificate_problem(cert_path(folder, i))]
    if ca_cert_file.is_file() and (problem := certificate_problem(ca_cert_file)):
        raise ValueError(f"the CA certificate {problem}: every certificate it signed is refused; make a new CA "
                         f"(in an empty folder) and new certificates for every identity")
    if ca_cert_file.is_file() and not ca_key_file.is_file():
        # A host that received its credentials without the CA's key (the way it should be): nothing to sign.
        if todo:
            why = "; ".join(p for i in todo if (p := certificate_problem(cert_path(folder, i)))
                            and cert_path(folder, i).is_file())
            raise ValueError(f"{folder} holds {ca_cert_file.name} but not the CA key {ca_key_file.name}: cannot "
                             f"make certificates for {todo}; make them where the CA key is kept"
                             + (f" ({why})" if why else ""))
        return {CA_NAME: ca_cert_file, **{i: cert_path(folder, i) for i in idents}}
    if ca_cert_file.is_file() and ca_key_file.is_file():
        ca_key = serialization.load_pem_private_key(read_secret(ca_key_file, binary=True), password=None)
        ca_cert = x509.load_pem_x509_certificate(ca_cert_file.read_bytes())
    else:
        ca_key = ec.generate_private_key(ec.SECP256R1())
        ca_name = x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, "d3fields"),
                             x509.NameAttribute(NameOID.COMMON_NAME, "d3fields test CA")])
        ca_cert = (x509.CertificateBuilder().subject_name(ca_name).issuer_name(ca_name)
                   .public_key(ca_key.public_key()).serial_number(x509.random_serial_number())
                   .not_valid_before(start).not_valid_after(now + _dt.timedelta(days=max(days, 3650)))
                   .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
                   .add_extension(x509.KeyUsage(digital_signature=False, content_commitment=False,
                                                key_encipherment=False, data_encipherment=False,
                                                key_agreement=False, key_cert_sign=True, crl_sign=True,
                                                encipher_only=False, decipher_only=False), critical=True)
                   .add_extension(x509.SubjectKeyIdentifier.from_public_key(ca_key.public_key()), critical=False)
                   .sign(ca_key, hashes.SHA256()))
        _write_private(ca_key_file, ca_key.private_bytes(pem, pkcs8, no_password))
        _write_public(ca_cert_file, ca_cert.public_bytes(pem))

    written = {CA_NAME: ca_cert_file}
    hosts = list(router_hosts) if router_hosts else [ROUTER_IDENTITY, "localhost", "127.0.0.1"]
    for ident in idents:
        crt, key = cert_path(folder, ident), key_path(folder, ident)
        written[ident] = crt
        if ident not in todo:
            continue
        priv = ec.generate_private_key(ec.SECP256R1())
        names = [ident] + (hosts if ident == ROUTER_IDENTITY else [])
        cert = (x509.CertificateBuilder()
                .subject_name(x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, "d3fields"),
                                         x509.NameAttribute(NameOID.COMMON_NAME, ident)]))
                .issuer_name(ca_cert.subject).public_key(priv.public_key())
                .serial_number(x509.random_serial_number()).not_valid_before(start).not_valid_after(end)
                .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
                .add_extension(x509.SubjectAlternativeName(_san_entries(dict.fromkeys(names))), critical=False)
                # Every identity may be a TLS server (a router, a listening peer) and a client.
                .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH,
                                                      ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False)
                .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()),
                               critical=False)
                .sign(ca_key, hashes.SHA256()))
        _write_private(key, priv.private_bytes(pem, pkcs8, no_password))
        _write_public(crt, cert.public_bytes(pem))
    return written


def common_name(cert_file: str | Path) -> str:
    """The subject common name of a PEM certificate (the identity the router's ACL sees)."""
    from cryptography import x509
    from cryptography.x509.oid import NameOID

    cert = x509.load_pem_x509_certificate(Path(cert_file).read_bytes())
    attrs = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
    if not attrs:
        raise ValueError(f"certificate {cert_file} has no common name")
    return str(attrs[0].value)


def check_private_file(path: str | Path, what: str) -> Path:
    """`path` must be a regular file of this user that no one else may read (mode 0600 or stricter)."""
    p = Path(path).expanduser()
    try:
        st = p.stat()
    except OSError as exc:
        raise SecretError(f"{what} {p} cannot be read: {exc.strerror}") from None
    if not stat.S_ISREG(st.st_mode):
        raise SecretError(f"{what} {p} is not a regular file")
    if st.st_uid != os.getuid():
        raise SecretError(f"{what} {p} belongs to uid {st.st_uid}, not to this user (uid {os.getuid()})")
    if st.st_mode & 0o077:
        raise SecretError(f"{what} {p} may be read by other users (mode {oct(st.st_mode & 0o777)}): chmod 600 it")
    return p


def read_secret(path: str | Path, what: str = "secret file", binary: bool = False):
    """The content of a private file (see check_private_file); text is stripped of surrounding whitespace."""
    p = check_private_file(path, what)
    data = p.read_bytes()
    return data if binary else data.decode().strip()
