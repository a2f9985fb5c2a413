# prometheus-adapter configuration exposing the pdcmatch_queue_depth gauge as a custom Pods
# metric (custom.metrics.k8s.io) for hpa.yaml. Merge the rule into the adapter's own config
# (the prometheus-adapter Helm chart reads this ConfigMap's config.yaml; set its namespace to
# the adapter's). It assumes Prometheus scrapes the pods through the prometheus.io/* annotations
# of deployment.yaml and labels each series with `namespace` and `pod`, as the usual
# kubernetes-pods scrape job does.
apiVersion: v1
kind: ConfigMap
metadata:
  name: prometheus-adapter
  labels:
    app: prometheus-adapter
data:
  config.yaml: |
    rules:
      - seriesQuery: 'pdcmatch_queue_depth{namespace!="",pod!=""}'
        resources:
          overrides:
            namespace: {resource: "namespace"}
            pod: {resource: "pod"}
        name:
          matches: "^pdcmatch_queue_depth$"
          as: "pdcmatch_queue_depth"
        # A gauge: the current value per pod (the HPA averages over pods itself).
        metricsQuery: 'sum(pdcmatch_queue_depth{<<.LabelMatchers>>}) by (<<.GroupBy>>)'
