# Kubernetes Indexed Job running `mbf-pipe prepare` over N shards of the scenes.
# Each pod gets JOB_COMPLETION_INDEX = 0..N-1 and prepares shard (index+1)/N into the
# shared volume; failed pods are retried and skip finished shard files. Afterwards run
#   mbf-pipe prepare --merge-index /work
# (e.g. as a second Job). Run `mbf-pipe pairs /data --out /work` once before this Job.
apiVersion: batch/v1
kind: Job
metadata:
  name: mbf-prepare
spec:
  completionMode: Indexed
  completions: 16      # N
  parallelism: 16
  backoffLimit: 32
  template:
    spec:
      restartPolicy: OnFailure
      containers:
        - name: prepare
          image: mbf-pipe:latest   # an image with the mbf-pipe binary on PATH
          env:
            - name: N
              value: "16"          # keep equal to completions
          command: ["/bin/sh", "-c"]
          args:
            - exec mbf-pipe --jobs 4 prepare /data --out /work --shard "$((JOB_COMPLETION_INDEX + 1))/$N"
          resources:
            requests: { cpu: "4", memory: 3Gi }
            limits: { memory: 4Gi }
          volumeMounts:
            - { name: data, mountPath: /data, readOnly: true }
            - { name: work, mountPath: /work }
      volumes:
        - name: data
          persistentVolumeClaim: { claimName: mbf-data }
        - name: work
          persistentVolumeClaim: { claimName: mbf-work }
