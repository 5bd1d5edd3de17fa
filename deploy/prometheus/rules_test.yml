# promtool test rules rules_test.yml  (run by `make test-deploy`, tests/deploy/test_deploy_prometheus.py)
rule_files:
  - rules.yml
evaluation_interval: 1m

tests:
  # Slow answers: every Identify lands in the 0.5-1 s bucket, 10 per minute. Fast answers: 10-25 ms.
  - interval: 1m
    input_series:
      - series: 'roboeye_stage_seconds_bucket{service="embed_gate", stage="total", le="0.025"}'
        values: '0x30'
      - series: 'roboeye_stage_seconds_bucket{service="embed_gate", stage="total", le="0.5"}'
        values: '0x30'
      - series: 'roboeye_stage_seconds_bucket{service="embed_gate", stage="total", le="1"}'
        values: '0+10x30'
      - series: 'roboeye_stage_seconds_bucket{service="embed_gate", stage="total", le="+Inf"}'
        values: '0+10x30'
    alert_rule_test:
      - eval_time: 5m
        alertname: RoboEyeIdentifyLatencyP99High
        exp_alerts: []   # pending: not yet 10 minutes
      - eval_time: 20m
        alertname: RoboEyeIdentifyLatencyP99High
        exp_alerts:
          - exp_labels:
              severity: warning
            exp_annotations:
              summary: "Identify p99 latency is 995ms (limit 500 ms)"
              description: >
                The 99th percentile of the embed-gate's total Identify time has been above 0.5 s for 10
                minutes. Check the per-stage panels: re-rank time (re-ranker pool saturated, scale it or check
                its queue depth), embed time (CPU pool saturated), or a high gate fire rate after a new catalog.
    promql_expr_test:
      - expr: roboeye:identify_seconds:p99_5m
        eval_time: 20m
        exp_samples:
          - labels: 'roboeye:identify_seconds:p99_5m'
            value: 0.995

  - interval: 1m
    input_series:
      - series: 'roboeye_stage_seconds_bucket{service="embed_gate", stage="total", le="0.025"}'
        values: '0+10x30'
      - series: 'roboeye_stage_seconds_bucket{service="embed_gate", stage="total", le="0.5"}'
        values: '0+10x30'
      - series: 'roboeye_stage_seconds_bucket{service="embed_gate", stage="total", le="+Inf"}'
        values: '0+10x30'
    alert_rule_test:
      - eval_time: 25m
        alertname: RoboEyeIdentifyLatencyP99High
        exp_alerts: []

  # 10% of answers degraded because the re-ranker is unreachable; its target is down.
  - interval: 1m
    input_series:
      - series: 'roboeye_gate_decisions_total{job="roboeye-embed-gate", policy="auto", decision="rerank"}'
        values: '0+60x40'
      - series: 'roboeye_gate_decisions_total{job="roboeye-embed-gate", policy="auto", decision="keep_2d"}'
        values: '0+540x40'
      - series: 'roboeye_degraded_answers_total{job="roboeye-embed-gate", reason="reranker_unavailable"}'
        values: '0+60x40'
      - series: 'up{job="roboeye-reranker", instance="10.0.0.7:9100"}'
        values: '1 1 1 0x37'
      - series: 'up{job="roboeye-embed-gate", instance="10.0.0.5:9100"}'
        values: '1x40'
    alert_rule_test:
      - eval_time: 20m
        alertname: RoboEyeDegradedAnswersHigh
        exp_alerts:
          - exp_labels:
              severity: warning
            exp_annotations:
              summary: "10% of Identify answers fell back to the 2D ranking"
              description: >
                More than 5% of answers are degraded (re-ranker unreachable, overloaded, out of time, or
                serving another catalog version). The reason label of roboeye_degraded_answers_total says which.
      - eval_time: 20m
        alertname: RoboEyeRerankerUnavailable
        exp_alerts:
          - exp_labels:
              severity: critical
            exp_annotations:
              summary: "No re-ranker instance is up"
              description: >
                Prometheus reaches no re-ranker /metrics endpoint. Identify still answers, from the 2D ranking
                only (degraded): Recall@1 drops to the 2D-only figure. Check the GPU node pool and the pods.
      - eval_time: 20m
        alertname: RoboEyeRerankerUnreachableFromEmbedGate
        exp_alerts:
          - exp_labels:
              severity: warning
            exp_annotations:
              summary: "embed-gate cannot reach the re-ranker (1 degraded answers/s)"
              description: >
                Calls from embed-gate to the re-ranker fail with UNAVAILABLE although re-ranking was wanted.
                Check the NetworkPolicy, the re-ranker Service endpoints and TLS settings.
      - eval_time: 2m
        alertname: RoboEyeRerankerUnavailable
        exp_alerts: []
    promql_expr_test:
      - expr: roboeye:degraded_answers:ratio_rate5m
        eval_time: 20m
        exp_samples:
          - labels: 'roboeye:degraded_answers:ratio_rate5m'
            value: 0.1

  # The re-ranker job vanished altogether (no pods, no series): still unavailable.
  - interval: 1m
    input_series:
      - series: 'up{job="roboeye-embed-gate", instance="10.0.0.5:9100"}'
        values: '1x10'
    alert_rule_test:
      - eval_time: 5m
        alertname: RoboEyeRerankerUnavailable
        exp_alerts:
          - exp_labels:
              severity: critical
            exp_annotations:
              summary: "No re-ranker instance is up"
              description: >
                Prometheus reaches no re-ranker /metrics endpoint. Identify still answers, from the 2D ranking
                only (degraded): Recall@1 drops to the 2D-only figure. Check the GPU node pool and the pods.

  # 1 in 100 healthy answers degraded, one re-ranker of two down: no degraded alert, no unavailable alert.
  - interval: 1m
    input_series:
      - series: 'roboeye_gate_decisions_total{policy="auto", decision="keep_2d"}'
        values: '0+100x30'
      - series: 'roboeye_degraded_answers_total{reason="deadline"}'
        values: '0+1x30'
      - series: 'up{job="roboeye-reranker", instance="10.0.0.7:9100"}'
        values: '0x30'
      - series: 'up{job="roboeye-reranker", instance="10.0.0.8:9100"}'
        values: '1x30'
    alert_rule_test:
      - eval_time: 20m
        alertname: RoboEyeDegradedAnswersHigh
        exp_alerts: []
      - eval_time: 20m
        alertname: RoboEyeRerankerUnavailable
        exp_alerts: []

  # Identify: 5% UNAVAILABLE, 20% INVALID_ARGUMENT (client errors: no alert for those); health checks
  # are not counted in the denominator.
  - interval: 1m
    input_series:
      - series: 'grpc_server_handled_total{grpc_service="roboeye.v1.Identifier", grpc_method="Identify", grpc_code="OK"}'
        values: '0+75x20'
      - series: 'grpc_server_handled_total{grpc_service="roboeye.v1.Identifier", grpc_method="Identify", grpc_code="UNAVAILABLE"}'
        values: '0+5x20'
      - series: 'grpc_server_handled_total{grpc_service="roboeye.v1.Identifier", grpc_method="Identify", grpc_code="INVALID_ARGUMENT"}'
        values: '0+20x20'
      - series: 'grpc_server_handled_total{grpc_service="grpc.health.v1.Health", grpc_method="Check", grpc_code="OK"}'
        values: '0+10000x20'
      - series: 'grpc_server_handled_total{grpc_service="roboeye.v1.Reranker", grpc_method="Rerank", grpc_code="OK"}'
        values: '0+100x20'
    alert_rule_test:
      - eval_time: 15m
        alertname: RoboEyeErrorRateHigh
        exp_alerts:
          - exp_labels:
              severity: warning
              grpc_service: roboeye.v1.Identifier
              grpc_code: UNAVAILABLE
            exp_annotations:
              summary: "roboeye.v1.Identifier: 5% of calls end in UNAVAILABLE"
              description: >
                More than 1% of calls to roboeye.v1.Identifier ended with UNAVAILABLE for 5
                minutes (client errors INVALID_ARGUMENT / NOT_FOUND and client cancellations are left out).

  # Queue rejections: 1/s on the re-ranker's batcher.
  - interval: 1m
    input_series:
      - series: 'roboeye_rejected_calls_total{service="geometric_rerank", reason="queue_full"}'
        values: '0+60x20'
      - series: 'roboeye_rejected_calls_total{service="embed_gate", reason="queue_full"}'
        values: '0+1x20'
    alert_rule_test:
      - eval_time: 15m
        alertname: RoboEyeCallsRejected
        exp_alerts:
          - exp_labels:
              severity: warning
              service: geometric_rerank
              reason: queue_full
            exp_annotations:
              summary: "geometric_rerank refuses 1 calls/s (queue_full)"
              description: >
                Micro-batch queues are full, so calls get RESOURCE_EXHAUSTED before any work. Scale the pool
                (the HPA may be at maxReplicas) or raise --max-queue if latency allows.

  # Catalog built at t=0 and never replaced: stale after 2 days (+15 m for); fresh at 1 day. The
  # re-ranker has a new version from 48 h on: version skew with the embed-gate, and a refused reload.
  - interval: 1m
    input_series:
      - series: 'roboeye_catalog_created_timestamp_seconds{service="embed_gate"}'
        values: '0x3100'
      - series: 'roboeye_catalog_info{service="embed_gate", version="20261201T000000Z-aaaaaa", embedder="rootsift_vlad", scorer="sift_ransac"}'
        values: '1x3100'
      - series: 'roboeye_catalog_info{service="geometric_rerank", version="20261201T000000Z-aaaaaa", embedder="rootsift_vlad", scorer="sift_ransac"}'
        values: '1x2879 _x221'
      - series: 'roboeye_catalog_info{service="geometric_rerank", version="20261203T000000Z-bbbbbb", embedder="rootsift_vlad", scorer="sift_ransac"}'
        values: '_x2880 1x220'
      - series: 'roboeye_catalog_reloads_total{service="embed_gate", result="refused"}'
        values: '0x2880 1x220'
    alert_rule_test:
      - eval_time: 24h
        alertname: RoboEyeCatalogStale
        exp_alerts: []
      - eval_time: 24h
        alertname: RoboEyeCatalogVersionSkew
        exp_alerts: []
      - eval_time: 50h
        alertname: RoboEyeCatalogStale
        exp_alerts:
          - exp_labels:
              severity: warning
              service: embed_gate
            exp_annotations:
              summary: "embed_gate serves a catalog built 2d 2h 0m 0s ago"
              description: >
                The served catalog is older than 2 days: the re-index CronJob has not published (see its last
                Job's logs) or the services do not pick new versions up (--watch-seconds, volume mount).
      - eval_time: 50h
        alertname: RoboEyeCatalogVersionSkew
        exp_alerts:
          - exp_labels:
              severity: warning
            exp_annotations:
              summary: "2 catalog versions are served at once"
              description: >
                Pods serve different catalog versions for more than 15 minutes. The re-ranker refuses calls for
                another version, so such answers are degraded. Check roboeye_catalog_reloads_total{result="refused"}.
      - eval_time: 2890m
        alertname: RoboEyeCatalogReloadRefused
        exp_alerts:
          - exp_labels:
              severity: warning
              service: embed_gate
            exp_annotations:
              summary: "embed_gate refused a newly published catalog"
              description: >
                A published catalog failed validation (checksums, dimension, backend) and the service kept the
                old one. The service log names the version and the reason.

  # NOT_IN_CATALOG answers: 5% for a day, then 30% (new SKUs arrive unindexed). The jump alerts once
  # it has lasted 30 minutes; a cell that has always seen 30% does not alert.
  - interval: 1m
    input_series:
      - series: 'roboeye_verdicts_total{job="roboeye-embed-gate", verdict="identified"}'
        values: '0+95x1440 136870+70x179'
      - series: 'roboeye_verdicts_total{job="roboeye-embed-gate", verdict="not_in_catalog"}'
        values: '0+5x1440 7230+30x179'
      - series: 'roboeye_verdicts_total{job="roboeye-embed-gate", verdict="unspecified"}'
        values: '0+50x1619'
    alert_rule_test:
      - eval_time: 1400m
        alertname: RoboEyeNotInCatalogRateJump
        exp_alerts: []
      - eval_time: 1460m
        alertname: RoboEyeNotInCatalogRateJump
        exp_alerts: []   # pending: not yet 30 minutes
      - eval_time: 1505m
        alertname: RoboEyeNotInCatalogRateJump
        exp_alerts:
          - exp_labels:
              severity: warning
            exp_annotations:
              summary: "30% of Identify answers are NOT_IN_CATALOG (more than twice the last day's share)"
              description: >
                For 30 minutes more than 10% of the calibrated answers, and more than twice their share over the
                last day, looked like calibration's answers of items the catalog lacks. Most likely the catalog
                fell behind the warehouse (new SKUs not indexed yet: run the re-index job), or the cell's cameras,
                lighting or totes changed (re-calibrate with gate train). Until then such items go to a person.
    promql_expr_test:
      - expr: roboeye:not_in_catalog:ratio_rate30m
        eval_time: 1400m
        exp_samples:
          - labels: 'roboeye:not_in_catalog:ratio_rate30m'
            value: 0.05
      - expr: roboeye:not_in_catalog:ratio_rate30m
        eval_time: 1505m
        exp_samples:
          - labels: 'roboeye:not_in_catalog:ratio_rate30m'
            value: 0.3

  - interval: 1m
    input_series:
      - series: 'roboeye_verdicts_total{job="roboeye-embed-gate", verdict="identified"}'
        values: '0+70x1619'
      - series: 'roboeye_verdicts_total{job="roboeye-embed-gate", verdict="not_in_catalog"}'
        values: '0+30x1619'
    alert_rule_test:
      - eval_time: 1505m
        alertname: RoboEyeNotInCatalogRateJump
        exp_alerts: []

  # Drift: calibration IDENTIFIED 40% of its answers. Live answers at 40% for 2 hours, then a camera
  # change: 10%. The alert waits for the hour's share to fall under 20% and then 15 minutes.
  - interval: 1m
    input_series:
      - series: 'roboeye_calibration_identified_share{job="roboeye-embed-gate", service="embed_gate"}'
        values: '0.4x240'
      - series: 'roboeye_verdicts_total{job="roboeye-embed-gate", verdict="identified"}'
        values: '0+40x120 4800+10x120'
      - series: 'roboeye_verdicts_total{job="roboeye-embed-gate", verdict="ambiguous"}'
        values: '0+60x120 7200+90x120'
    alert_rule_test:
      - eval_time: 119m
        alertname: RoboEyeIdentifiedShareDrop
        exp_alerts: []
      - eval_time: 165m
        alertname: RoboEyeIdentifiedShareDrop
        exp_alerts: []   # pending: under half since about 160m
      - eval_time: 190m
        alertname: RoboEyeIdentifiedShareDrop
        exp_alerts:
          - exp_labels:
              severity: warning
            exp_annotations:
              summary: "10% of Identify answers were IDENTIFIED over the last hour, under half of calibration's share"
              description: >
                The live answers have drifted from the calibration the served catalog was published with: fewer
                than half as many are IDENTIFIED as on its calibration photos (roboeye_calibration_identified_share;
                the manifest's confidence stats hold calibration's top 2D score and confidence distributions, the
                dashboard shows the live ones). A camera, its focus or exposure, the lighting or the totes changed.
                Re-calibrate: gate train on fresh photos from the cell as it is now, then bundle promote.
    promql_expr_test:
      - expr: roboeye:identified:ratio_rate1h
        eval_time: 119m
        exp_samples:
          - labels: 'roboeye:identified:ratio_rate1h'
            value: 0.4

  # The same calibration, and live answers that keep its share: silent.
  - interval: 1m
    input_series:
      - series: 'roboeye_calibration_identified_share{job="roboeye-embed-gate", service="embed_gate"}'
        values: '0.4x240'
      - series: 'roboeye_verdicts_total{job="roboeye-embed-gate", verdict="identified"}'
        values: '0+38x240'
      - series: 'roboeye_verdicts_total{job="roboeye-embed-gate", verdict="ambiguous"}'
        values: '0+62x240'
    alert_rule_test:
      - eval_time: 230m
        alertname: RoboEyeIdentifiedShareDrop
        exp_alerts: []

  # Exception-station feedback: 10 IDENTIFIED answers fed back a minute, 1 of them wrong (precision 0.9),
  # against a catalog calibrated for 0.99. Over 100 such records within about 10 minutes, then 30 minutes
  # pending.
  - interval: 1m
    input_series:
      - series: 'roboeye_calibration_target_precision{job="roboeye-embed-gate", service="embed_gate"}'
        values: '0.99x120'
      - series: 'roboeye_feedback_records_total{job="roboeye-embed-gate", verdict="identified", outcome="right"}'
        values: '0+9x120'
      - series: 'roboeye_feedback_records_total{job="roboeye-embed-gate", verdict="identified", outcome="wrong"}'
        values: '0+1x120'
      - series: 'roboeye_feedback_records_total{job="roboeye-embed-gate", verdict="not_in_catalog", outcome="wrong"}'
        values: '0+5x120'
    alert_rule_test:
      - eval_time: 5m
        alertname: RoboEyeFedBackPrecisionLow
        exp_alerts: []   # under 100 records yet
      - eval_time: 30m
        alertname: RoboEyeFedBackPrecisionLow
        exp_alerts: []   # pending
      - eval_time: 60m
        alertname: RoboEyeFedBackPrecisionLow
        exp_alerts:
          - exp_labels:
              severity: warning
            exp_annotations:
              summary: "90% of the IDENTIFIED answers fed back over the last day named the right item, under the catalog's target precision"
              description: >
                Over the last day at least 100 IDENTIFIED answers came back from the exception stations, and fewer
                of them named the true item than the precision the served catalog was calibrated for
                (roboeye_calibration_target_precision). Robots are picking on wrong answers. Look at the wrong
                ones (roboeye feedback export: queries_feedback.csv) for a pattern: look-alike or new items, a
                changed cell. Re-calibrate with them (gate train --queries, then bundle promote), and add the
                new items (index add --catalog catalog_additions.csv). Only answers someone fed back count: if
                the stations see only the answers that went wrong, this precision is lower than the robots'.
    promql_expr_test:
      - expr: roboeye:feedback_identified_precision:ratio_1d
        eval_time: 60m
        exp_samples:
          - labels: 'roboeye:feedback_identified_precision:ratio_1d'
            value: 0.9

  # The same precision on too few records (one IDENTIFIED answer fed back every 10 minutes, half wrong):
  # silent. And a catalog without a calibrator (its target is NaN): silent however many.
  - interval: 10m
    input_series:
      - series: 'roboeye_calibration_target_precision{job="roboeye-embed-gate", service="embed_gate"}'
        values: '0.99x60'
      - series: 'roboeye_feedback_records_total{job="roboeye-embed-gate", verdict="identified", outcome="right"}'
        values: '0+1x60'
      - series: 'roboeye_feedback_records_total{job="roboeye-embed-gate", verdict="identified", outcome="wrong"}'
        values: '0+1x60'
    alert_rule_test:
      - eval_time: 590m
        alertname: RoboEyeFedBackPrecisionLow
        exp_alerts: []
  - interval: 10m
    input_series:
      - series: 'roboeye_calibration_target_precision{job="roboeye-embed-gate", service="embed_gate"}'
        values: 'NaN NaN NaN NaN NaN NaN NaN NaN NaN NaN NaN NaN NaN'
      - series: 'roboeye_feedback_records_total{job="roboeye-embed-gate", verdict="identified", outcome="right"}'
        values: '0+50x12'
      - series: 'roboeye_feedback_records_total{job="roboeye-embed-gate", verdict="identified", outcome="wrong"}'
        values: '0+50x12'
    alert_rule_test:
      - eval_time: 120m
        alertname: RoboEyeFedBackPrecisionLow
        exp_alerts: []

  # All fed-back IDENTIFIED answers right, on plenty of records: silent.
  - interval: 1m
    input_series:
      - series: 'roboeye_calibration_target_precision{job="roboeye-embed-gate", service="embed_gate"}'
        values: '0.99x120'
      - series: 'roboeye_feedback_records_total{job="roboeye-embed-gate", verdict="identified", outcome="right"}'
        values: '0+10x120'
      - series: 'roboeye_feedback_records_total{job="roboeye-embed-gate", verdict="identified", outcome="wrong"}'
        values: '0x120'
    alert_rule_test:
      - eval_time: 100m
        alertname: RoboEyeFedBackPrecisionLow
        exp_alerts: []

