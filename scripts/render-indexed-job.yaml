# Kubernetes Indexed Job: COMPLETIONS pods, pod i renders shard i of COMPLETIONS.
#   kubectl apply -f scripts/render-indexed-job.yaml
# Kubernetes sets JOB_COMPLETION_INDEX in every pod; FACEGEN_SHARD_COUNT must equal
# `completions`. Scenes and renders live on a shared volume; a restarted pod skips the
# scenes whose annotation.json already exists.
apiVersion: batch/v1
kind: Job
metadata:
  name: facegen-render
spec:
  completionMode: Indexed
  completions: 100
  parallelism: 20
  backoffLimitPerIndex: 3
  template:
    spec:
      restartPolicy: Never
      containers:
        - name: render
          image: facefit:latest          # an image with the repository, target/release and .venv
          workingDir: /opt/facefit
          command: ["target/release/facegen", "render",
                    "--scenes", "/data/scenes", "--out", "/data/renders",
                    "--device", "cpu", "--workers", "1"]
          env:
            - name: FACEGEN_SHARD_COUNT
              value: "100"               # = completions
            - name: FACEFIT_ROOT         # where render.py and .venv are in the image
              value: /opt/facefit
          resources:
            requests: {cpu: "16", memory: 16Gi}
            # limits: {nvidia.com/gpu: 1}  # and --device optix
          volumeMounts:
            - {name: data, mountPath: /data}
      volumes:
        - name: data
          persistentVolumeClaim: {claimName: facegen-data}
