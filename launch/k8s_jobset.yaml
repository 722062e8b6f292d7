# Kubernetes JobSet: N GPU pods, one d4m-jax process per pod (all 8 GPUs of the node each).
#
#   kubectl apply -f launch/k8s_jobset.yaml        # after editing image, command, N, volumes
#
# Needs the JobSet controller (jobset.x-k8s.io). JobSet gives the pods a headless service
# named after the JobSet (network.enableDNSHostnames), so pod i is reachable as
#   <jobset>-<replicatedJob>-0-<i>.<jobset>   e.g. d4m-train-workers-0-0.d4m-train
# Pod 0 hosts the JAX coordinator. Each pod is one completion index of an Indexed Job, so
# Kubernetes sets JOB_COMPLETION_INDEX (= process id); d4m_jax.distributed.initialize() reads it
# with D4M_NUM_PROCESSES and D4M_COORDINATOR_ADDRESS below. Keep parallelism, completions and
# D4M_NUM_PROCESSES equal. Without JobSet use launch/k8s_indexed_job.yaml.
apiVersion: jobset.x-k8s.io/v1alpha2
kind: JobSet
metadata:
  name: d4m-train
spec:
  network:
    enableDNSHostnames: true
  failurePolicy:
    maxRestarts: 3          # a failed pod restarts the whole run, which resumes from checkpoints
  replicatedJobs:
    - name: workers
      replicas: 1
      template:
        spec:
          parallelism: 4
          completions: 4
          completionMode: Indexed
          backoffLimit: 0
          template:
            spec:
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
                      value: d4m-train-workers-0-0.d4m-train:12321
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
                - name: checkpoints      # must be shared (ReadWriteMany) by all pods
                  persistentVolumeClaim:
                    claimName: d4m-checkpoints
                - name: dshm
                  emptyDir:
                    medium: Memory
