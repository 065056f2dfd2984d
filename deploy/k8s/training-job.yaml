# Data-parallel depth_trainer on several machines: an Indexed Job of WORLD_SIZE pods, one rank each,
# with torchrun's variables (what scripts/train_distributed.sh sets on one machine). Pod k gets
# RANK = its completion index; rank 0 serves the TCPStore rendezvous, reached through the headless
# Service as depth-train-0.depth-train. batch_size in the config is per rank.
#   kubectl apply -f deploy/k8s/training-job.yaml
# The image is the project's (Dockerfile); the data and out_dir live on a ReadWriteMany volume that
# every rank mounts: rank 0 writes checkpoints and logs there, every rank reads --resume from it.
# CPU: Gloo. A CUDA build of LibTorch would use one GPU per pod (nvidia.com/gpu: 1, device: cuda).
apiVersion: v1
kind: Service
metadata:
  name: depth-train
spec:
  clusterIP: None  # headless: a DNS name per pod, for the rendezvous
  selector:
    job-name: depth-train
  ports:
    - name: rendezvous
      port: 29500
---
apiVersion: batch/v1
kind: Job
metadata:
  name: depth-train
spec:
  completionMode: Indexed
  completions: 4   # WORLD_SIZE
  parallelism: 4   # all ranks at once: they wait for each other
  backoffLimit: 0  # a rank that dies fails the others (collective error); restart the Job with --resume
  template:
    spec:
      subdomain: depth-train  # pods resolve as depth-train-<index>.depth-train
      restartPolicy: Never
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
      containers:
        - name: trainer
          image: recurrent-depth:latest
          command: ["/bin/sh", "-c"]
          # RANK comes from the completion index; "exec" so that SIGTERM reaches depth_trainer, which
          # then stops every rank at the same step and saves last.ckpt.
          args:
            - >-
              RANK=$JOB_COMPLETION_INDEX LOCAL_RANK=0
              exec /usr/local/bin/depth_trainer
              --config=/work/configs/real/completion_recurrent.textproto
              --out_dir=/work/out/train/distributed
              --dist_timeout_s=900
          env:
            - name: WORLD_SIZE
              value: "4"
            - name: MASTER_ADDR
              value: depth-train-0.depth-train
            - name: MASTER_PORT
              value: "29500"
          ports:
            - containerPort: 29500
              name: rendezvous
          resources:
            requests:
              cpu: "8"
              memory: 16Gi
            limits:
              memory: 24Gi
          volumeMounts:
            - name: work
              mountPath: /work
      volumes:
        - name: work
          persistentVolumeClaim:
            claimName: depth-train-work  # ReadWriteMany: configs, data, checkpoints
