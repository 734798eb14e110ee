"""Certificates outside their validity period, over real TLS on loopback: the router (a Python router session
with the committed mutual-TLS configuration) refuses a client whose certificate has expired or is not valid
yet, a client refuses a router whose certificate has expired, and the project says so itself before it dials:
`open_session` names the file and the date, `d3f certs` renews an expired identity certificate and refuses to
sign with an expired CA. Certificates of the deployment's CA with chosen dates are made here with
`cryptography`; each refused one has a control that differs only in its dates and is accepted."""

from __future__ import annotations

import datetime as dt
import json
import os
import re
import shutil
from pathlib import Path

import pytest
import zenoh
from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from shared import security
from shared.bus import open_session
from shared.config import ConfigError
from tests.conftest import free_port
from tests.test_security import _bus_cfg, _router_config

NOW = dt.datetime.now(dt.timezone.utc)
DAY = dt.timedelta(days=1)
VALIDITY = {"valid": (NOW - DAY, NOW + DAY), "expired": (NOW - 30 * DAY, NOW - DAY),
            "not yet valid": (NOW + DAY, NOW + 30 * DAY)}
REFUSED = r"^Unable to connect to any of \[Single\(tls/localhost:\d+\)\]"
PEM = serialization.Encoding.PEM


def _name(cn: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, "d3fields"),
                      x509.NameAttribute(NameOID.COMMON_NAME, cn)])


def _write_key(path: Path, key) -> None:
    path.write_bytes(key.private_bytes(PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()))
    os.chmod(path, 0o600)


def signed(folder: Path, ca_dir: Path, identity: str, start: dt.datetime, end: dt.datetime,
          names: tuple = ()) -> Path:
    """`folder` as `d3f certs` lays it out for one identity: the CA's certificate from `ca_dir`, and a
    certificate of `identity` signed by that CA, valid from `start` to `end` (the rest as `make_certs` makes)."""
    folder.mkdir(parents=True, exist_ok=True)
    ca_key = serialization.load_pem_private_key((ca_dir / "ca-key.pem").read_bytes(), password=None)
    ca = x509.load_pem_x509_certificate((ca_dir / "ca.pem").read_bytes())
    key = ec.generate_private_key(ec.SECP256R1())
    sans = [x509.DNSName(n) for n in (identity, *names)]
    cert = (x509.CertificateBuilder().subject_name(_name(identity)).issuer_name(ca.subject)
            .public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(start).not_valid_after(end)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.SubjectAlternativeName(sans), critical=False)
            .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
                           critical=False)
            .sign(ca_key, hashes.SHA256()))
    (folder / f"{identity}.pem").write_bytes(cert.public_bytes(PEM))
    _write_key(folder / f"{identity}-key.pem", key)
    if folder != ca_dir:
        shutil.copy(ca_dir / "ca.pem", folder / "ca.pem")
    return folder


def _raw_client(port: int, folder: Path, identity: str) -> zenoh.Config:
    """A TLS client configuration written by hand, past the project's own checks: what reaches the router is
    exactly the certificate in `folder`."""
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", json.dumps([f"tls/localhost:{port}"]))
    conf.insert_json5("connect/timeout_ms", "1000")
    for k, v in (("root_ca_certificate", folder / "ca.pem"), ("connect_certificate", folder / f"{identity}.pem"),
                 ("connect_private_key", folder / f"{identity}-key.pem")):
        conf.insert_json5(f"transport/link/tls/{k}", json.dumps(str(v)))
    conf.insert_json5("transport/link/tls/enable_mtls", "true")
    conf.insert_json5("transport/link/tls/verify_name_on_connect", "true")
    return conf


@pytest.fixture(scope="module")
def ca(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("ca")
    security.make_certs(d, ["router", "viewer"])
    return d


@pytest.fixture(scope="module")
def router(ca):
    port = free_port()
    session = zenoh.open(_router_config("tls", port, ca))
    yield port
    session.close()


@pytest.mark.parametrize("when", ["expired", "not yet valid"])
def test_the_router_refuses_a_client_certificate_outside_its_validity(router, ca, tmp_path, when):
    bad = signed(tmp_path / "bad", ca, "viewer", *VALIDITY[when])
    with pytest.raises(zenoh.ZError, match=REFUSED):
        zenoh.open(_raw_client(router, bad, "viewer"))
    # The control: the same CA, name and extensions, valid dates: the router takes it.
    good = signed(tmp_path / "good", ca, "viewer", *VALIDITY["valid"])
    session = zenoh.open(_raw_client(router, good, "viewer"))
    try:
        assert list(session.info.routers_zid())
    finally:
        session.close()


def test_a_client_refuses_a_router_whose_certificate_expired(ca, tmp_path):
    stale = signed(tmp_path / "router", ca, "router", *VALIDITY["expired"], names=("localhost", "127.0.0.1"))
    port = free_port()
    session = zenoh.open(_router_config("tls", port, stale))
    try:
        with pytest.raises(zenoh.ZError, match=REFUSED):
            zenoh.open(_raw_client(port, ca, "viewer"))  # the client's own certificate is valid (see above)
    finally:
        session.close()


@pytest.mark.parametrize("when,says", [
    ("expired", r"expired on \d{4}-\d\d-\d\d "),
    ("not yet valid", r"is not valid before \d{4}-\d\d-\d\d .* \(this host's clock"),
])
def test_open_session_refuses_its_own_certificate_outside_its_validity_naming_the_file(ca, tmp_path, when, says):
    bad = signed(tmp_path / "bad", ca, "viewer", *VALIDITY[when])
    where = re.escape(str(bad / "viewer.pem"))
    with pytest.raises(ConfigError, match=rf"^bus\.tls_dir: certificate of 'viewer' {where} {says}"):
        open_session(_bus_cfg(free_port(), bad, timeout_ms=1000), "viewer")


def test_open_session_refuses_an_expired_ca_certificate(tmp_path):
    d = tmp_path / "old"
    d.mkdir()
    key = ec.generate_private_key(ec.SECP256R1())
    start, end = VALIDITY["expired"]
    cert = (x509.CertificateBuilder().subject_name(_name("old CA")).issuer_name(_name("old CA"))
            .public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(start).not_valid_after(end)
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .sign(key, hashes.SHA256()))
    (d / "ca.pem").write_bytes(cert.public_bytes(PEM))
    _write_key(d / "ca-key.pem", key)
    signed(d, d, "viewer", *VALIDITY["valid"])
    where = re.escape(str(d / "ca.pem"))
    with pytest.raises(ConfigError, match=rf"^bus\.tls_dir: CA certificate {where} expired on "):
        open_session(_bus_cfg(free_port(), d, timeout_ms=1000), "viewer")
    with pytest.raises(ValueError, match=rf"^the CA certificate {where} expired on .*make a new CA"):
        security.make_certs(d, ["viewer"])


def test_d3f_certs_renews_an_expired_identity_certificate_and_keeps_valid_ones(tmp_path):
    d = tmp_path / "certs"
    security.make_certs(d, ["viewer", "planner"])
    signed(d, d, "viewer", *VALIDITY["expired"])
    kept = (d / "planner.pem").read_bytes()
    assert security.certificate_problem(d / "viewer.pem").startswith(f"{d / 'viewer.pem'} expired on ")
    security.make_certs(d, ["viewer", "planner"])
    assert security.certificate_problem(d / "viewer.pem") == ""
    assert (d / "planner.pem").read_bytes() == kept
    # On a host without the CA key nothing can be renewed: it says which certificate is out of date.
    signed(d, d, "planner", *VALIDITY["not yet valid"])
    (d / "ca-key.pem").unlink()
    with pytest.raises(ValueError, match=rf"cannot make certificates for \['planner'\].*"
                                         rf"\({re.escape(str(d / 'planner.pem'))} is not valid before "):
        security.make_certs(d, ["viewer", "planner"])
