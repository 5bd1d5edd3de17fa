# Mutual TLS between embed-gate and the re-ranker, issued by cert-manager (cert-manager.io/v1; install
# cert-manager in the cluster first) from a private CA that lives in this namespace only:
#   Issuer roboeye-selfsigned -> Certificate roboeye-ca          (the CA; Secret roboeye-ca)
#   Issuer roboeye-ca         -> Certificate roboeye-reranker    (server + client auth; Secret roboeye-reranker-tls)
#                             -> Certificate roboeye-embed-gate  (client auth;          Secret roboeye-embed-gate-tls)
# Each leaf Secret holds tls.crt, tls.key and ca.crt (the CA), mounted read-only at /tls in its pods.
# Identities are the certificates' names (DNS SAN = CN): the re-ranker serves Rerank to
# roboeye-embed-gate only (--allow-client); embed-gate checks the re-ranker's name roboeye-reranker
# (--reranker-name). The re-ranker's certificate also signs its own exec health probe in (client auth).
# Rotation: cert-manager renews a leaf 30 days before it expires (new key every time); the services read
# their certificates at start-up, so the Deployments carry a Reloader annotation that restarts them on a
# renewed Secret (deploy/README.md, "Certificates").
apiVersion: cert-manager.io/v1
kind: Issuer
metadata:
  name: roboeye-selfsigned
spec:
  selfSigned: {}
---
apiVersion: cert-manager.io/v1
kind: Certificate
metadata:
  name: roboeye-ca
spec:
  isCA: true
  commonName: roboeye-ca
  secretName: roboeye-ca
  duration: 43800h       # 5 years
  renewBefore: 2160h     # 90 days: re-issue the leaves and restart both Deployments when it renews
  privateKey:
    algorithm: ECDSA
    size: 256
  issuerRef:
    group: cert-manager.io
    kind: Issuer
    name: roboeye-selfsigned
---
apiVersion: cert-manager.io/v1
kind: Issuer
metadata:
  name: roboeye-ca
spec:
  ca:
    secretName: roboeye-ca
---
apiVersion: cert-manager.io/v1
kind: Certificate
metadata:
  name: roboeye-reranker
spec:
  secretName: roboeye-reranker-tls
  commonName: roboeye-reranker
  dnsNames: [roboeye-reranker]   # the host of --reranker=dns:///roboeye-reranker:50052
  usages: [digital signature, key encipherment, server auth, client auth]
  duration: 2160h        # 90 days
  renewBefore: 720h      # 30 days
  privateKey:
    algorithm: ECDSA
    size: 256
    rotationPolicy: Always
  issuerRef:
    group: cert-manager.io
    kind: Issuer
    name: roboeye-ca
---
apiVersion: cert-manager.io/v1
kind: Certificate
metadata:
  name: roboeye-embed-gate
spec:
  secretName: roboeye-embed-gate-tls
  commonName: roboeye-embed-gate
  # the identity the re-ranker's --allow-client names, and the name exception stations check on Admin
  dnsNames: [roboeye-embed-gate]
  usages: [digital signature, key encipherment, client auth, server auth]
  duration: 2160h
  renewBefore: 720h
  privateKey:
    algorithm: ECDSA
    size: 256
    rotationPolicy: Always
  issuerRef:
    group: cert-manager.io
    kind: Issuer
    name: roboeye-ca
