# Alerts on the metrics both services export (services/common/metrics.py). Unit tests: rules_test.yml
# (`promtool test rules deploy/prometheus/rules_test.yml`). Job names: roboeye-embed-gate and
# roboeye-reranker (prometheus.yml, prometheus-kubernetes.yml).
groups:
  - name: roboeye.recording
    interval: 30s
    rules:
      - record: roboeye:identify_seconds:p99_5m
        expr: >
          histogram_quantile(0.99,
            sum by (le) (rate(roboeye_stage_seconds_bucket{service="embed_gate", stage="total"}[5m])))
      - record: roboeye:identify_answers:rate5m
        expr: sum(rate(roboeye_gate_decisions_total[5m]))
      - record: roboeye:degraded_answers:ratio_rate5m
        expr: >
          sum(rate(roboeye_degraded_answers_total[5m]))
          / clamp_min(sum(rate(roboeye_gate_decisions_total[5m])), 1e-9)
      - record: roboeye:not_in_catalog:ratio_rate30m
        expr: >
          sum(rate(roboeye_verdicts_total{verdict="not_in_catalog"}[30m]))
          / clamp_min(sum(rate(roboeye_verdicts_total{verdict!="unspecified"}[30m])), 1e-9)
      - record: roboeye:identified:ratio_rate1h
        expr: >
          sum(rate(roboeye_verdicts_total{verdict="identified"}[1h]))
          / clamp_min(sum(rate(roboeye_verdicts_total{verdict!="unspecified"}[1h])), 1e-9)
      # Exception-station feedback (Admin.RecordFeedback), over the last day: how many IDENTIFIED answers
      # were fed back, and the share of them whose top item was the true one. No records: no precision
      # (0/0), never a precision of 0.
      - record: roboeye:feedback_identified_answers:increase1d
        expr: sum(increase(roboeye_feedback_records_total{verdict="identified"}[1d]))
      - record: roboeye:feedback_identified_precision:ratio_1d
        expr: >
          sum(increase(roboeye_feedback_records_total{verdict="identified", outcome="right"}[1d]))
          / sum(increase(roboeye_feedback_records_total{verdict="identified"}[1d]))

  - name: roboeye.alerts
    rules:
      - alert: RoboEyeIdentifyLatencyP99High
        expr: >
          histogram_quantile(0.99,
            sum by (le) (rate(roboeye_stage_seconds_bucket{service="embed_gate", stage="total"}[5m])))
          > 0.5
        for: 10m
        labels:
          severity: warning
        annotations:
          summary: "Identify p99 latency is {{ $value | humanizeDuration }} (limit 500 ms)"
          description: >
            The 99th percentile of the embed-gate's total Identify time has been above 0.5 s for 10
            minutes. Check the per-stage panels: re-rank time (re-ranker pool saturated, scale it or check
            its queue depth), embed time (CPU pool saturated), or a high gate fire rate after a new catalog.

      - alert: RoboEyeDegradedAnswersHigh
        expr: >
          sum(rate(roboeye_degraded_answers_total[5m]))
          / sum(rate(roboeye_gate_decisions_total[5m]))
          > 0.05
        for: 10m
        labels:
          severity: warning
        annotations:
          summary: "{{ $value | humanizePercentage }} of Identify answers fell back to the 2D ranking"
          description: >
            More than 5% of answers are degraded (re-ranker unreachable, overloaded, out of time, or
            serving another catalog version). The reason label of roboeye_degraded_answers_total says which.

      - alert: RoboEyeRerankerUnavailable
        expr: (max(up{job="roboeye-reranker"}) or vector(0)) == 0
        for: 2m
        labels:
          severity: critical
        annotations:
          summary: "No re-ranker instance is up"
          description: >
            Prometheus reaches no re-ranker /metrics endpoint. Identify still answers, from the 2D ranking
            only (degraded): Recall@1 drops to the 2D-only figure. Check the GPU node pool and the pods.

      - alert: RoboEyeRerankerUnreachableFromEmbedGate
        expr: sum(rate(roboeye_degraded_answers_total{reason="reranker_unavailable"}[5m])) > 0.1
        for: 5m
        labels:
          severity: warning
        annotations:
          summary: "embed-gate cannot reach the re-ranker ({{ $value | humanize }} degraded answers/s)"
          description: >
            Calls from embed-gate to the re-ranker fail with UNAVAILABLE although re-ranking was wanted.
            Check the NetworkPolicy, the re-ranker Service endpoints and TLS settings.

      - alert: RoboEyeErrorRateHigh
        expr: >
          sum by (grpc_service, grpc_code) (
            rate(grpc_server_handled_total{grpc_service=~"roboeye\\.v1\\..*",
                 grpc_code!~"OK|INVALID_ARGUMENT|NOT_FOUND|CANCELLED"}[5m]))
          / ignoring (grpc_code) group_left
          sum by (grpc_service) (rate(grpc_server_handled_total{grpc_service=~"roboeye\\.v1\\..*"}[5m]))
          > 0.01
        for: 5m
        labels:
          severity: warning
        annotations:
          summary: "{{ $labels.grpc_service }}: {{ $value | humanizePercentage }} of calls end in {{ $labels.grpc_code }}"
          description: >
            More than 1% of calls to {{ $labels.grpc_service }} ended with {{ $labels.grpc_code }} for 5
            minutes (client errors INVALID_ARGUMENT / NOT_FOUND and client cancellations are left out).

      - alert: RoboEyeCallsRejected
        expr: sum by (service, reason) (rate(roboeye_rejected_calls_total[5m])) > 0.5
        for: 5m
        labels:
          severity: warning
        annotations:
          summary: "{{ $labels.service }} refuses {{ $value | humanize }} calls/s ({{ $labels.reason }})"
          description: >
            Micro-batch queues are full, so calls get RESOURCE_EXHAUSTED before any work. Scale the pool
            (the HPA may be at maxReplicas) or raise --max-queue if latency allows.

      - alert: RoboEyeCatalogStale
        expr: time() - max by (service) (roboeye_catalog_created_timestamp_seconds) > 2 * 86400
        for: 15m
        labels:
          severity: warning
        annotations:
          summary: "{{ $labels.service }} serves a catalog built {{ $value | humanizeDuration }} ago"
          description: >
            The served catalog is older than 2 days: the re-index CronJob has not published (see its last
            Job's logs) or the services do not pick new versions up (--watch-seconds, volume mount).

      - alert: RoboEyeCatalogVersionSkew
        expr: count(count by (version) (roboeye_catalog_info)) > 1
        for: 15m
        labels:
          severity: warning
        annotations:
          summary: "{{ $value }} catalog versions are served at once"
          description: >
            Pods serve different catalog versions for more than 15 minutes. The re-ranker refuses calls for
            another version, so such answers are degraded. Check roboeye_catalog_reloads_total{result="refused"}.

      - alert: RoboEyeCatalogReloadRefused
        expr: sum by (service) (increase(roboeye_catalog_reloads_total{result="refused"}[30m])) > 0
        labels:
          severity: warning
        annotations:
          summary: "{{ $labels.service }} refused a newly published catalog"
          description: >
            A published catalog failed validation (checksums, dimension, backend) and the service kept the
            old one. The service log names the version and the reason.

      - alert: RoboEyeNotInCatalogRateJump
        expr: >
          sum(rate(roboeye_verdicts_total{verdict="not_in_catalog"}[30m]))
          / sum(rate(roboeye_verdicts_total{verdict!="unspecified"}[30m]))
          > 0.1
          and
          sum(rate(roboeye_verdicts_total{verdict="not_in_catalog"}[30m]))
          / sum(rate(roboeye_verdicts_total{verdict!="unspecified"}[30m]))
          > 2 * (
            sum(rate(roboeye_verdicts_total{verdict="not_in_catalog"}[1d]))
            / sum(rate(roboeye_verdicts_total{verdict!="unspecified"}[1d])))
        for: 30m
        labels:
          severity: warning
        annotations:
          summary: "{{ $value | humanizePercentage }} of Identify answers are NOT_IN_CATALOG (more than twice the last day's share)"
          description: >
            For 30 minutes more than 10% of the calibrated answers, and more than twice their share over the
            last day, looked like calibration's answers of items the catalog lacks. Most likely the catalog
            fell behind the warehouse (new SKUs not indexed yet: run the re-index job), or the cell's cameras,
            lighting or totes changed (re-calibrate with gate train). Until then such items go to a person.

      - alert: RoboEyeIdentifiedShareDrop
        expr: >
          roboeye:identified:ratio_rate1h
          < 0.5 * max(roboeye_calibration_identified_share{service="embed_gate"})
          and
          sum(increase(roboeye_verdicts_total{verdict!="unspecified"}[1h])) > 100
        for: 15m
        labels:
          severity: warning
        annotations:
          summary: "{{ $value | humanizePercentage }} of Identify answers were IDENTIFIED over the last hour, under half of calibration's share"
          description: >
            The live answers have drifted from the calibration the served catalog was published with: fewer
            than half as many are IDENTIFIED as on its calibration photos (roboeye_calibration_identified_share;
            the manifest's confidence stats hold calibration's top 2D score and confidence distributions, the
            dashboard shows the live ones). A camera, its focus or exposure, the lighting or the totes changed.
            Re-calibrate: gate train on fresh photos from the cell as it is now, then bundle promote.

      - alert: RoboEyeFedBackPrecisionLow
        expr: >
          roboeye:feedback_identified_precision:ratio_1d
          < on() min(roboeye_calibration_target_precision{service="embed_gate"})
          and on()
          roboeye:feedback_identified_answers:increase1d >= 100
        for: 30m
        labels:
          severity: warning
        annotations:
          summary: "{{ $value | humanizePercentage }} of the IDENTIFIED answers fed back over the last day named the right item, under the catalog's target precision"
          description: >
            Over the last day at least 100 IDENTIFIED answers came back from the exception stations, and fewer
            of them named the true item than the precision the served catalog was calibrated for
            (roboeye_calibration_target_precision). Robots are picking on wrong answers. Look at the wrong
            ones (roboeye feedback export: queries_feedback.csv) for a pattern: look-alike or new items, a
            changed cell. Re-calibrate with them (gate train --queries, then bundle promote), and add the
            new items (index add --catalog catalog_additions.csv). Only answers someone fed back count: if
            the stations see only the answers that went wrong, this precision is lower than the robots'.
