// node-opcua as a client of the face: run by benchmarks/face_interop.py --node-opcua DIR
// (DIR holds node_modules with node-opcua: `npm install node-opcua` there, not in the repo).
// Argument: a JSON object {url, ns, clientUri, certPem, keyPem, pkiDir, passwords}. Prints one
// JSON object per step on stdout ({"step": ..., ...}); face_interop.py judges them.
"use strict";

const {
  OPCUAClient,
  OPCUACertificateManager,
  MessageSecurityMode,
  SecurityPolicy,
  UserTokenType,
  AttributeIds,
  DataType,
  EndpointDescription,
  UserTokenPolicy,
} = require("node-opcua");

const cfg = JSON.parse(process.argv[2]);
const KC = `ns=${cfg.ns};s=Edge.Loops.top.Kc`;

function out(step, fields) {
  console.log(JSON.stringify({ step, ...fields }));
}

function errorText(err) {
  return String((err && err.message) || err).split("\n")[0];
}

async function certificateManager() {
  const mgr = new OPCUACertificateManager({ rootFolder: cfg.pkiDir, automaticallyAcceptUnknownCertificate: true });
  await mgr.initialize();
  return mgr;
}

function newClient(mode, policy, mgr) {
  return OPCUAClient.create({
    applicationName: "node-opcua interop",
    applicationUri: cfg.clientUri,
    endpointMustExist: false, // the endpoint check bypassed: the client asks for what it wants
    securityMode: mode,
    securityPolicy: policy,
    certificateFile: cfg.certPem,
    privateKeyFile: cfg.keyPem,
    clientCertificateManager: mgr,
    connectionStrategy: { maxRetry: 0, initialDelay: 100, maxDelay: 200 },
    requestedSessionTimeout: 20000,
  });
}

function user(name, password) {
  return { type: UserTokenType.UserName, userName: name, password: password ?? cfg.passwords[name] };
}

// node-opcua looks the channel's (mode, policy) up among the server's endpoints before it
// sends CreateSession, even with endpointMustExist: false; a client with that check bypassed
// answers itself with a #None endpoint of its own making. This does so on this client only.
function bypassEndpointCheck(client) {
  const forged = () => {
    const real = client._serverEndpoints[0];
    return new EndpointDescription({
      endpointUrl: real.endpointUrl,
      server: real.server,
      serverCertificate: real.serverCertificate,
      securityMode: MessageSecurityMode.None,
      securityPolicyUri: SecurityPolicy.None,
      userIdentityTokens: [
        new UserTokenPolicy({ policyId: "username", tokenType: UserTokenType.UserName, securityPolicyUri: SecurityPolicy.None }),
      ],
      transportProfileUri: real.transportProfileUri,
      securityLevel: 0,
    });
  };
  client.findEndpoint = forged;
  client.findEndpointForSecurity = forged;
}

// A #None channel forced against the secure-only face: discovery answers, a session does not.
async function noneChannel(mgr) {
  const client = newClient(MessageSecurityMode.None, SecurityPolicy.None, mgr);
  await client.connect(cfg.url);
  bypassEndpointCheck(client);
  const endpoints = await client.getEndpoints();
  out("none-endpoints", {
    endpoints: endpoints.map((e) => ({
      policy: e.securityPolicyUri.split("#")[1],
      mode: MessageSecurityMode[e.securityMode],
      tokens: (e.userIdentityTokens || []).map((t) => `${UserTokenType[t.tokenType]}:${(t.securityPolicyUri || "").split("#")[1]}`),
    })),
  });
  try {
    const session = await client.createSession(user("vera"));
    let kc;
    try {
      kc = (await session.read({ nodeId: KC, attributeId: AttributeIds.Value })).statusCode.name;
    } catch (err) {
      kc = errorText(err);
    }
    let write;
    try {
      const status = await session.write({
        nodeId: KC,
        attributeId: AttributeIds.Value,
        value: { value: { dataType: DataType.Double, value: 0.19 } },
      });
      write = status.name;
    } catch (err) {
      write = errorText(err);
    }
    out("none-session", { created: true, read: kc, viewerWritesKc019: write });
    await session.close();
  } catch (err) {
    out("none-session", { created: false, error: errorText(err) });
  }
  await client.disconnect();
}

// Secure channel, Basic256Sha256 SignAndEncrypt: a viewer's Kc write, an engineer's, a wrong password.
async function secure(mgr, step, name, password, kc) {
  const client = newClient(MessageSecurityMode.SignAndEncrypt, SecurityPolicy.Basic256Sha256, mgr);
  await client.connect(cfg.url);
  try {
    const session = await client.createSession(user(name, password));
    let write;
    try {
      const status = await session.write({
        nodeId: KC,
        attributeId: AttributeIds.Value,
        value: { value: { dataType: DataType.Double, value: kc } },
      });
      write = status.name;
    } catch (err) {
      write = errorText(err); // the face refuses a whole Write request beyond the role: a service fault
    }
    const read = await session.read({ nodeId: KC, attributeId: AttributeIds.Value });
    out(step, { session: true, write, value: kc, read: read.value.value });
    await session.close();
  } catch (err) {
    out(step, { session: false, error: errorText(err) });
  }
  await client.disconnect();
}

async function main() {
  const mgr = await certificateManager();
  await noneChannel(mgr);
  await secure(mgr, "secure-vera", "vera", undefined, 0.21);
  await secure(mgr, "secure-erin", "erin", undefined, 0.22);
  await secure(mgr, "secure-wrong-password", "vera", "not-her-password", 0.23);
  await mgr.dispose();
}

main().then(
  () => process.exit(0),
  (err) => {
    out("error", { error: errorText(err) });
    process.exit(1);
  },
);
