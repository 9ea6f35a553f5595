apiVersion: 1
providers:
  - name: evadrive
    folder: evadrive
    type: file
    disableDeletion: true
    allowUiUpdates: false
    options:
      path: /var/lib/grafana/dashboards
      foldersFromFilesStructure: false
