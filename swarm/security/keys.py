"""A swarm's certificate authority and the certificates it issues, in one key directory.

Everything here uses the ``cryptography`` package (X.509 and ECDSA P-256 with SHA-256); nothing is
hand-rolled. :class:`KeyDir` is what ``swarm keys init|issue|list|revoke`` wraps
(:mod:`swarm.cli.keys`).

Layout of a key directory (mode 0700):

| file              | what                                                      | mode | goes to            |
|-------------------|-----------------------------------------------------------|------|--------------------|
| ``ca.pem``        | the swarm CA's certificate (its subject O = swarm name)   | 0644 | every host         |
| ``ca.key``        | the CA's private key: whoever holds it can mint members   | 0600 | nowhere: keep it on the issuing machine, offline |
| ``<cn>.pem``      | the certificate of one identity, e.g. ``agent-3.rovers5.pem`` | 0644 | the host that runs it |
| ``<cn>.key``      | its private key                                           | 0600 | that host only     |
| ``revoked.txt``   | revoked common names, one per line                        | 0644 | where ACLs are generated |

Common names follow :mod:`swarm.security.identity`. Certificates: X.509 v3, ECDSA P-256, SHA-256,
a random 159-bit serial, the CA valid ``ca_days`` (10 years by default) with BasicConstraints
CA:true, pathlen 0; a member valid ``days`` (1 year) with CA:false, key usage digitalSignature,
extended key usage clientAuth (the router: serverAuth and clientAuth) and a subjectAltName: the CN
as a DNS name, and for the router also ``localhost``, 127.0.0.1, ::1 and every ``hosts`` entry
(the names and addresses clients connect to: Zenoh checks them, ``verify_name_on_connect``).
So a member's certificate cannot pose as the router.
"""

from __future__ import annotations

import datetime
import ipaddress
import os
import stat
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from swarm.errors import ConfigError
from swarm.security.identity import Identity, Role, make_identity, parse_common_name
from swarm.transport.keys import validate_swarm_name
from swarm.transport.session import TlsFiles

CA_CERT = "ca.pem"
CA_KEY = "ca.key"
REVOKED = "revoked.txt"
CA_DAYS = 3650
MEMBER_DAYS = 365
_BACKDATE = datetime.timedelta(minutes=5)  # clocks of companion computers a little behind the issuer's


@dataclass(frozen=True)
class Issued:
    """One certificate of the directory: who, its files, until when, and whether it is revoked."""

    identity: Identity
    files: TlsFiles
    not_after: datetime.datetime
    serial: int
    revoked: bool


def _write(path: Path, data: bytes, mode: int) -> None:
    """Write ``data`` to ``path`` with ``mode`` whatever the umask (via a temporary file, then rename)."""
    tmp = path.with_name(f".{path.name}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, mode)
    try:
        os.fchmod(fd, mode)
        os.write(fd, data)
        os.fsync(fd)
    finally:
        os.close(fd)
    os.replace(tmp, path)


def _new_key() -> ec.EllipticCurvePrivateKey:
    return ec.generate_private_key(ec.SECP256R1())


def _key_pem(key: ec.EllipticCurvePrivateKey) -> bytes:
    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption())


def _key_usage(*, cert_sign: bool) -> x509.KeyUsage:
    return x509.KeyUsage(digital_signature=not cert_sign, content_commitment=False, key_encipherment=False,
                         data_encipherment=False, key_agreement=False, key_cert_sign=cert_sign, crl_sign=cert_sign,
                         encipher_only=False, decipher_only=False)


def _alt_names(identity: Identity, hosts: Sequence[str]) -> list[x509.GeneralName]:
    names: list[x509.GeneralName] = [x509.DNSName(identity.common_name)]
    if identity.role is Role.ROUTER:
        hosts = ["localhost", "127.0.0.1", "::1", *hosts]
    for host in hosts:
        try:
            name: x509.GeneralName = x509.IPAddress(ipaddress.ip_address(host))
        except ValueError:
            if not host or not all(part and part.replace("-", "").isalnum() and part.isascii() for part in host.split(".")):
                raise ConfigError(f"host {host!r} must be an IP address or a DNS name", field="hosts") from None
            name = x509.DNSName(host)
        if name not in names:
            names.append(name)
    return names


def check_private_key_mode(path: Path) -> None:
    """Refuse a private key that others than its owner may read (ConfigError naming the file)."""
    try:
        mode = path.stat().st_mode
    except FileNotFoundError:
        raise ConfigError(f"no such private key {path}", field="keys") from None
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise ConfigError(f"private key {path} is readable by others (mode {stat.S_IMODE(mode):04o}): chmod 600 it",
                          field="keys")


class KeyDir:
    """The key directory at ``path`` (see the module docstring for its layout).

    Open an existing one with ``KeyDir(path)``; create one with :meth:`init`. Raises
    :class:`~swarm.errors.ConfigError` for a missing or foreign CA, unreadable or loose files.
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        ca = self.path / CA_CERT
        if not ca.is_file():
            raise ConfigError(f"{self.path} holds no {CA_CERT}: create it with `swarm keys init`", field="keys")
        self.ca_cert = x509.load_pem_x509_certificate(ca.read_bytes())
        names = self.ca_cert.subject.get_attributes_for_oid(NameOID.ORGANIZATION_NAME)
        if len(names) != 1:
            raise ConfigError(f"{ca} is not a swarm CA (no single O = swarm name in its subject)", field="keys")
        self.swarm = validate_swarm_name(str(names[0].value))

    # ---- creation ------------------------------------------------------------------------------------
    @classmethod
    def init(cls, path: str | os.PathLike[str], swarm: str, *, days: int = CA_DAYS, force: bool = False) -> KeyDir:
        """Create the swarm CA of ``swarm`` in ``path`` (made 0700). Refuses to replace an existing
        CA unless ``force`` (which orphans every certificate it issued: that is how a whole swarm's
        keys are rotated at once)."""
        validate_swarm_name(swarm)
        _check_days(days)
        path = Path(path)
        if (path / CA_CERT).exists() and not force:
            raise ConfigError(f"{path / CA_CERT} exists; pass force to replace the CA (every issued certificate "
                              "then stops working)", field="keys")
        path.mkdir(parents=True, exist_ok=True)
        os.chmod(path, 0o700)
        key = _new_key()
        name = x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, swarm),
                          x509.NameAttribute(NameOID.COMMON_NAME, f"swarm CA {swarm}"[:64])])
        now = datetime.datetime.now(datetime.UTC)
        cert = (
            x509.CertificateBuilder()
            .subject_name(name)
            .issuer_name(name)
            .public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - _BACKDATE)
            .not_valid_after(now + datetime.timedelta(days=days))
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(_key_usage(cert_sign=True), critical=True)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
            .sign(key, hashes.SHA256())
        )
        _write(path / CA_KEY, _key_pem(key), 0o600)
        _write(path / CA_CERT, cert.public_bytes(serialization.Encoding.PEM), 0o644)
        return cls(path)

    def issue(self, role: str | Role, ident: str | int | None = None, *, hosts: Sequence[str] = (), days: int = MEMBER_DAYS,
              renew: bool = False) -> Issued:
        """Issue the certificate of ``role`` [``ident``] (see :func:`~swarm.security.identity.make_identity`).

        A principal that was revoked gets the next generation (a new CN, so the ACL can keep the
        revoked one out). One that holds a valid certificate already is refused unless ``renew``
        (a new key and certificate under the same CN, e.g. before it expires). ``hosts``: for the
        router, the addresses and names its clients connect to.
        """
        _check_days(days)
        ca_key = self._ca_key()
        identity = make_identity(role, self.swarm, ident)
        if hosts and identity.role is not Role.ROUTER:
            raise ConfigError("only the router's certificate names hosts", field="hosts")
        same = [c for c in self.issued(include_revoked=True) if c.identity.principal == identity.principal]
        live = [c for c in same if not c.revoked]
        if live and not renew:
            raise ConfigError(f"{live[-1].identity.common_name} is already issued (valid until {live[-1].not_after:%Y-%m-%d}); "
                              "renew it, or revoke it first", field="role")
        generation = live[-1].identity.generation if live else 1 + max((c.identity.generation for c in same), default=0)
        identity = make_identity(role, self.swarm, ident, generation=generation)
        key = _new_key()
        now = datetime.datetime.now(datetime.UTC)
        usages = [ExtendedKeyUsageOID.CLIENT_AUTH]
        if identity.role is Role.ROUTER:
            usages.insert(0, ExtendedKeyUsageOID.SERVER_AUTH)
        cert = (
            x509.CertificateBuilder()
            .subject_name(x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, self.swarm),
                                     x509.NameAttribute(NameOID.COMMON_NAME, identity.common_name)]))
            .issuer_name(self.ca_cert.subject)
            .public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - _BACKDATE)
            .not_valid_after(min(now + datetime.timedelta(days=days), self.ca_cert.not_valid_after_utc))
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(_key_usage(cert_sign=False), critical=True)
            .add_extension(x509.ExtendedKeyUsage(usages), critical=False)
            .add_extension(x509.SubjectAlternativeName(_alt_names(identity, hosts)), critical=False)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
            .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False)
            .sign(ca_key, hashes.SHA256())
        )
        files = self.files_of(identity)
        _write(files.key, _key_pem(key), 0o600)
        _write(files.cert, cert.public_bytes(serialization.Encoding.PEM), 0o644)
        return Issued(identity, files, cert.not_valid_after_utc, cert.serial_number, revoked=False)

    def ensure(self, identities: Iterable[Identity]) -> list[Issued]:
        """Issue whichever of ``identities`` (by principal) holds no valid certificate yet; all of them, issued."""
        have = {c.identity.principal: c for c in self.issued()}
        out = []
        for identity in identities:
            got = have.get(identity.principal)
            if got is None:
                ident = identity.agent if identity.agent is not None else identity.name
                if identity.agents is not None:
                    ident = f"{identity.agents[0]}-{identity.agents[1]}"
                got = self.issue(identity.role, ident)
            out.append(got)
        return out

    def revoke(self, cn: str) -> Identity:
        """Record ``cn`` as revoked (``revoked.txt``): :meth:`active` leaves it out, so ACLs generated
        from this directory deny it, and the principal's next :meth:`issue` gets a new generation.
        Zenoh has no revocation list: a router keeps admitting the CN until it runs with a new ACL."""
        identity = parse_common_name(cn, self.swarm)
        if not self.files_of(identity).cert.is_file():
            raise ConfigError(f"{cn} was not issued from {self.path}", field="cn")
        revoked = self.revoked()
        if cn not in revoked:
            _write(self.path / REVOKED, "".join(f"{c}\n" for c in [*sorted(revoked), cn]).encode(), 0o644)
        return identity

    # ---- reading -------------------------------------------------------------------------------------
    def _ca_key(self) -> ec.EllipticCurvePrivateKey:
        path = self.path / CA_KEY
        if not path.is_file():
            raise ConfigError(f"{path} is not here: issue certificates where the CA key is kept", field="keys")
        check_private_key_mode(path)
        key = serialization.load_pem_private_key(path.read_bytes(), password=None)
        if not isinstance(key, ec.EllipticCurvePrivateKey) or key.public_key() != self.ca_cert.public_key():
            raise ConfigError(f"{path} is not the key of {self.path / CA_CERT}", field="keys")
        return key

    def files_of(self, identity: Identity | str) -> TlsFiles:
        """The CA certificate, certificate and key paths of ``identity`` (or of a CN) in this directory."""
        cn = identity if isinstance(identity, str) else identity.common_name
        return TlsFiles(ca=self.path / CA_CERT, cert=self.path / f"{cn}.pem", key=self.path / f"{cn}.key")

    def tls_files(self, identity: Identity | str) -> TlsFiles:
        """:meth:`files_of`, checked for use: both files present, the key private (0600), the
        certificate issued by this CA, not revoked, not expired. ConfigError otherwise."""
        cn = identity if isinstance(identity, str) else identity.common_name
        parse_common_name(cn, self.swarm)
        files = self.files_of(cn)
        if not files.cert.is_file():
            raise ConfigError(f"no certificate {files.cert}: issue it with `swarm keys issue`", field="keys")
        check_private_key_mode(files.key)
        cert = self._load(files.cert)
        if cn in self.revoked():
            raise ConfigError(f"{cn} is revoked ({self.path / REVOKED})", field="keys")
        if cert.not_valid_after_utc <= datetime.datetime.now(datetime.UTC):
            raise ConfigError(f"{files.cert} expired on {cert.not_valid_after_utc:%Y-%m-%d}", field="keys")
        return files

    def _load(self, path: Path) -> x509.Certificate:
        cert = x509.load_pem_x509_certificate(path.read_bytes())
        try:
            cert.verify_directly_issued_by(self.ca_cert)
        except (ValueError, TypeError, InvalidSignature):
            raise ConfigError(f"{path} was not issued by {self.path / CA_CERT}", field="keys") from None
        return cert

    def revoked(self) -> set[str]:
        """The revoked common names."""
        path = self.path / REVOKED
        return {line.strip() for line in path.read_text().splitlines() if line.strip()} if path.is_file() else set()

    def issued(self, include_revoked: bool = False) -> list[Issued]:
        """Every certificate of this directory issued by its CA, by CN (revoked ones only if asked)."""
        revoked = self.revoked()
        out = []
        for path in sorted(self.path.glob("*.pem")):
            if path.name == CA_CERT:
                continue
            try:
                identity = parse_common_name(path.name.removesuffix(".pem"), self.swarm)
                cert = self._load(path)
            except ConfigError:
                continue  # not one of ours (a stray file, another swarm's certificate)
            cns = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
            if len(cns) != 1 or cns[0].value != identity.common_name:
                continue
            is_revoked = identity.common_name in revoked
            if is_revoked and not include_revoked:
                continue
            out.append(Issued(identity, self.files_of(identity), cert.not_valid_after_utc, cert.serial_number, is_revoked))
        return out

    def current(self, identity: Identity) -> Identity:
        """The identity with ``identity``'s principal that holds a valid certificate here (its
        latest generation), e.g. agent-3.v2.<swarm> after agent-3.<swarm> was revoked. ConfigError
        if there is none."""
        now = datetime.datetime.now(datetime.UTC)
        mine = [c for c in self.issued() if c.identity.principal == identity.principal and c.not_after > now]
        if not mine:
            raise ConfigError(f"{self.path} holds no valid certificate for {identity.principal}.{self.swarm}: "
                              f"issue it with `swarm keys issue`", field="keys")
        return max(mine, key=lambda c: c.identity.generation).identity

    def active(self) -> list[Identity]:
        """The identities an ACL generated from this directory admits: issued, not revoked, not expired."""
        now = datetime.datetime.now(datetime.UTC)
        return [c.identity for c in self.issued() if c.not_after > now]


def _check_days(days: int) -> None:
    if isinstance(days, bool) or not isinstance(days, int) or not 1 <= days <= 36500:
        raise ConfigError(f"validity {days!r} days must be an int in 1..36500", field="days")
