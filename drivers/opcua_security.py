"""OPC UA security for the driver, the plant server and ``edge certs create``.

Everything cryptographic is asyncua's: the policies (``asyncua.crypto.security_policies``),
certificate generation (``asyncua.crypto.cert_gen``, the application URI in the
subjectAltName as OPC 10000-6 6.2.2 requires) and the trust decision (``TrustStore`` +
``CertificateValidator``). What this module adds is the part asyncua leaves to the
application:

* one spelling of a security setting, ``POLICY[,MODE]`` or ``none``, shared by the YAML,
  the server's ``--security`` and the docs (the policy names of the OPC UA profiles);
* the trust-list folder laid out as other OPC UA stacks lay it out (UA-.NET, open62541's
  examples, UaExpert): ``pki/own/{certs,private}``, ``pki/trusted/{certs,crl}``,
  ``pki/issuers/{certs,crl}``, ``pki/rejected/certs``;
* a validator wrapper that copies a refused peer certificate to ``pki/rejected/certs``
  so the operator can trust it by moving one file (asyncua only raises).
"""

from __future__ import annotations

import re
import socket
from dataclasses import dataclass
from pathlib import Path

from asyncua import ua
from asyncua.common.utils import ServiceError
from asyncua.crypto import cert_gen, security_policies
from asyncua.crypto.truststore import TrustStore
from asyncua.crypto.validator import CertificateValidator, CertificateValidatorOptions
from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.x509.oid import ExtendedKeyUsageOID

POLICIES: dict[str, type[security_policies.SecurityPolicy]] = {
    "Basic256Sha256": security_policies.SecurityPolicyBasic256Sha256,
    "Aes128_Sha256_RsaOaep": security_policies.SecurityPolicyAes128Sha256RsaOaep,
    "Aes256_Sha256_RsaPss": security_policies.SecurityPolicyAes256Sha256RsaPss,
}
MODES = {"Sign": ua.MessageSecurityMode.Sign, "SignAndEncrypt": ua.MessageSecurityMode.SignAndEncrypt}
DEFAULT_SECURITY = "Basic256Sha256,SignAndEncrypt"

# the server-side enum names of (policy, mode) pairs
_SERVER_TYPES = {
    ("Basic256Sha256", "Sign"): "Basic256Sha256_Sign",
    ("Basic256Sha256", "SignAndEncrypt"): "Basic256Sha256_SignAndEncrypt",
    ("Aes128_Sha256_RsaOaep", "Sign"): "Aes128Sha256RsaOaep_Sign",
    ("Aes128_Sha256_RsaOaep", "SignAndEncrypt"): "Aes128Sha256RsaOaep_SignAndEncrypt",
    ("Aes256_Sha256_RsaPss", "Sign"): "Aes256Sha256RsaPss_Sign",
    ("Aes256_Sha256_RsaPss", "SignAndEncrypt"): "Aes256Sha256RsaPss_SignAndEncrypt",
}


@dataclass(frozen=True)
class Security:
    """A parsed security setting: ``policy`` None means no security at all."""

    policy: str | None
    mode: str | None

    @property
    def insecure(self) -> bool:
        return self.policy is None

    def __str__(self) -> str:
        return "none" if self.policy is None else f"{self.policy},{self.mode}"

    def policy_class(self) -> type[security_policies.SecurityPolicy]:
        assert self.policy is not None
        return POLICIES[self.policy]

    def message_mode(self) -> ua.MessageSecurityMode:
        return ua.MessageSecurityMode.None_ if self.mode is None else MODES[self.mode]

    def server_type(self) -> ua.SecurityPolicyType:
        if self.policy is None:
            return ua.SecurityPolicyType.NoSecurity
        assert self.mode is not None
        return getattr(ua.SecurityPolicyType, _SERVER_TYPES[(self.policy, self.mode)])


def parse_security(text: str) -> Security:
    """``none`` | ``POLICY`` (SignAndEncrypt) | ``POLICY,MODE``; ValueError naming the choices."""
    raw = text.strip()
    if raw.lower() == "none":
        return Security(None, None)
    policy, _, mode = (p.strip() for p in raw.partition(","))
    mode = mode or "SignAndEncrypt"
    if policy not in POLICIES:
        raise ValueError(f"unknown security policy {policy!r}; use none or one of {', '.join(POLICIES)}")
    if mode not in MODES:
        raise ValueError(f"unknown security mode {mode!r}; use {' or '.join(MODES)}")
    return Security(policy, mode)


# ---------------------------------------------------------------- the PKI folder


@dataclass(frozen=True)
class Pki:
    """The trust-list folder (see the module docstring for the layout)."""

    root: Path

    @property
    def own_certs(self) -> Path:
        return self.root / "own" / "certs"

    @property
    def own_private(self) -> Path:
        return self.root / "own" / "private"

    @property
    def trusted(self) -> Path:
        return self.root / "trusted" / "certs"

    @property
    def trusted_crl(self) -> Path:
        return self.root / "trusted" / "crl"

    @property
    def issuers(self) -> Path:
        return self.root / "issuers" / "certs"

    @property
    def issuers_crl(self) -> Path:
        return self.root / "issuers" / "crl"

    @property
    def rejected(self) -> Path:
        return self.root / "rejected" / "certs"

    def create(self) -> None:
        for folder in (
            self.own_certs,
            self.own_private,
            self.trusted,
            self.trusted_crl,
            self.issuers,
            self.issuers_crl,
            self.rejected,
        ):
            folder.mkdir(parents=True, exist_ok=True)
        self.own_private.chmod(0o700)

    def own_pair(self, name: str) -> tuple[Path, Path]:
        """Default (certificate, private key) paths of this application."""
        return self.own_certs / f"{name}.der", self.own_private / f"{name}.pem"


def cert_file_name(cert: x509.Certificate) -> str:
    """``<common name> [<sha1 thumbprint>].der``, the file name UA-.NET gives a certificate."""
    cns = cert.subject.get_attributes_for_oid(x509.NameOID.COMMON_NAME)
    cn = str(cns[0].value) if cns else "certificate"
    cn = re.sub(r"[^A-Za-z0-9._@-]+", "_", cn).strip("_") or "certificate"
    thumb = cert.fingerprint(hashes.SHA1()).hex().upper()
    return f"{cn} [{thumb}].der"


class RejectedCertificate(Exception):
    """The peer's certificate is not trusted; ``path`` is the copy in pki/rejected."""

    def __init__(self, path: Path, status: str) -> None:
        super().__init__(f"{status}: {path}")
        self.path = path
        self.status = status


class TrustListValidator:
    """asyncua's CertificateValidator over the pki trust list, remembering refused
    certificates in ``pki/rejected/certs`` (the folder the operator moves them from)."""

    def __init__(self, pki: Pki, *, peer: str = "server") -> None:
        self.pki = pki
        role = CertificateValidatorOptions.PEER_SERVER if peer == "server" else CertificateValidatorOptions.PEER_CLIENT
        self._store = TrustStore([pki.trusted, pki.issuers], [pki.trusted_crl, pki.issuers_crl])
        self._validator = CertificateValidator(CertificateValidatorOptions.TRUSTED_VALIDATION | role, self._store)
        self.last_rejected: RejectedCertificate | None = None
        self._empty = True

    async def load(self) -> None:
        """(Re)read the trust list: a certificate moved to trusted counts at the next connect."""
        self.pki.create()
        try:
            await self._store.load()
            self._empty = False
        except ValueError:  # cryptography refuses an empty store: nothing is trusted yet
            self._empty = True

    async def __call__(self, cert: x509.Certificate, app_description: ua.ApplicationDescription) -> None:
        await self.load()
        try:
            if self._empty:
                raise ServiceError(ua.StatusCodes.BadCertificateUntrusted)
            await self._validator.validate(cert, app_description)
        except ServiceError as exc:
            status = ua.StatusCode(ua.UInt32(exc.code)).name
            path = self.pki.rejected / cert_file_name(cert)
            path.write_bytes(cert.public_bytes(serialization.Encoding.DER))
            self.last_rejected = RejectedCertificate(path, status)
            raise


# ---------------------------------------------------------------- certificates


def create_certificate(
    cert_path: Path,
    key_path: Path,
    application_uri: str,
    *,
    common_name: str,
    server: bool = False,
    host_name: str | None = None,
    days: int = 365,
    overwrite: bool = False,
) -> bool:
    """A self-signed application instance certificate (DER) and its key (PEM), made by
    asyncua's cert_gen with ``application_uri`` and the host name in the subjectAltName.
    Returns False (and touches nothing) when both files exist and ``overwrite`` is off."""
    if cert_path.exists() and key_path.exists() and not overwrite:
        return False
    host = host_name or socket.gethostname()
    key = cert_gen.generate_private_key()
    san: list[x509.GeneralName] = [x509.UniformResourceIdentifier(application_uri), x509.DNSName(host)]
    if host != "localhost":
        san.append(x509.DNSName("localhost"))
    use = (
        [ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]
        if server
        else [ExtendedKeyUsageOID.CLIENT_AUTH]
    )
    cert = cert_gen.generate_self_signed_app_certificate(key, common_name, {}, san, extended=use, days=days)
    cert_path.parent.mkdir(parents=True, exist_ok=True)
    key_path.parent.mkdir(parents=True, exist_ok=True)
    key_path.write_bytes(cert_gen.dump_private_key_as_pem(key))
    key_path.chmod(0o600)
    cert_path.write_bytes(cert.public_bytes(serialization.Encoding.DER))
    return True


def load_certificate_file(path: Path) -> x509.Certificate:
    """A PEM or DER certificate; ValueError with the file name otherwise."""
    data = path.read_bytes()
    try:
        if b"-----BEGIN" in data:
            return x509.load_pem_x509_certificate(data)
        return x509.load_der_x509_certificate(data)
    except ValueError as exc:
        raise ValueError(f"{path}: not a PEM or DER certificate ({exc})") from None


def certificate_uris(cert: x509.Certificate) -> list[str]:
    """The URIs in a certificate's subjectAltName (the application URI lives there)."""
    try:
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName)
    except x509.ExtensionNotFound:
        return []
    return list(san.value.get_values_for_type(x509.UniformResourceIdentifier))
