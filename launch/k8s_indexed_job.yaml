# Plain Kubernetes (no JobSet controller): a headless Service plus an Indexed Job.
#
#   kubectl apply -f launch/k8s_indexed_job.yaml   # after editing image, command, N, volumes
#
# Pods of an Indexed Job are named <job>-<index>; with `subdomain` equal to the headless
# Service's name they resolve as <job>-<index>.<service>, so pod 0 (the JAX coordinator) is
# d4m-train-0.d4m-train. Kubernetes sets JOB_COMPLETION_INDEX (= process id) in every pod;
# d4m_jax.distributed.initialize() reads it with D4M_NUM_PROCESSES and D4M_COORDINATOR_ADDRESS.
# Keep parallelism, completions and D4M_NUM_PROCESSES equal.
apiVersion: v1
kind: Service
metadata:
  name: d4m-train
spec:
  clusterIP: None           # headless: per-pod DNS records, no load balancing
  publishNotReadyAddresses: true   # pods must find the coordinator before they are "ready"
  selector:
    job-name: d4m-train
  ports:
    - name: coordinator
      port: 12321
---
apiVersion: batch/v1
kind: Job
metadata:
  name: d4m-train
spec:
  parallelism: 4
  completions: 4
  completionMode: Indexed
  backoffLimit: 0
  template:
    metadata:
      labels:
        job-name: d4m-train
    spec:
      subdomain: d4m-train
      restartPolicy: Never
      containers:
        - name: d4m
          image: REGISTRY/d4m-jax:latest
          workingDir: /work/d4m-jax
          command: ["python", "-m", "experiments.adapt"]
          args:
            - --config=experiments/configs/presets_scale.py:cosmos_14b_32gpu
            - --config.data.path=/data/latents
            - --workdir=/checkpoints/da14b
          env:
            - name: D4M_DISTRIBUTED
              value: "1"
            - name: D4M_NUM_PROCESSES
              value: "4"
            - name: D4M_COORDINATOR_ADDRESS
              value: d4m-train-0.d4m-train:12321
            - name: XLA_FLAGS
              value: --xla_gpu_enable_latency_hiding_scheduler=true
          ports:
            - containerPort: 12321
              name: coordinator
          resources:
            limits:
              nvidia.com/gpu: 8
          volumeMounts:
            - name: data
              mountPath: /data
            - name: checkpoints
              mountPath: /checkpoints
            - name: dshm
              mountPath: /dev/shm
      volumes:
        - name: data
          persistentVolumeClaim:
            claimName: d4m-data
        - name: checkpoints        # must be shared (ReadWriteMany) by all pods
          persistentVolumeClaim:
            claimName: d4m-checkpoints
        - name: dshm
          emptyDir:
            medium: Memory
